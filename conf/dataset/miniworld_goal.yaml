# Single-room object-goal episodes ("Go to the red box and stop.", 3-6 m): the zoo agent's first
# curriculum stage; score them with env.success_distance=1.0 (the 3 m VLN radius would count most starts).
name: miniworld_goal
split: val_unseen
count: 30
style: goal
