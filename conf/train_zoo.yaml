# python tools/train_zoo.py  (the model-zoo agent; see tools/train_zoo.py)
preset: zoo_miniworld
seed: 0
out: zoo/streamvln_zoo_miniworld
stages:                    # curriculum, in order: episodes from the train split of each style
  - {style: goal, episodes: 600}
  - {style: r2r, episodes: 600}
chunk: 4                   # expert actions per call (StreamVLN decodes 4)
max_steps: 200             # per training rollout
success_distance: 1.0      # for the held-out checks during training (goal episodes are 3-6 m)
bc_epochs: 3
dagger_rounds: 2
dagger_episodes: 300
dagger_epochs: 1
beta: 0.3                  # expert's share of executed actions in DAgger rollouts
batch_size: 32
lr: 2.0e-3
weight_decay: 0.01
eval_episodes: 50
threads: 2
max_minutes: 90
tracker: wandb             # wandb (offline) | none

hydra:
  run:
    dir: ${out}
  job:
    chdir: false
  output_subdir: null
