# Single-room object-goal episodes ("Go to the red box and stop.", 3-6 m): the zoo agent's first
# curriculum stage, scored as it was trained: success within 1 m (the 3 m VLN radius would count most
# starts) and 120 steps (the teacher needs ~26); the env takes both from here.
name: miniworld_goal
loader: miniworld   # eval.datasets registry
split: val_unseen
count: 300
style: goal
success_distance: 1.0
max_steps: 120
