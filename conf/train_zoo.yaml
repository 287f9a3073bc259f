# python tools/train_zoo.py  (the model-zoo agent; see tools/train_zoo.py)
preset: zoo_miniworld
# The defaults train the shipped agent (zoo/streamvln_zoo_miniworld/README.md): 71 min on 2 CPU cores.
defaults:
  - logger: wandb                        # the shared group: wandb (offline) | none
  - env: miniworld                       # the shared group: camera, signs (the stages set max_steps and
                                         # success_distance, the model the frame size)
  - override hydra/job_logging: stdout   # progress goes to stdout; no empty train_zoo.log in `out`
  - _self_
vision:                    # tower shape and input size over the preset's (null: the preset's; +vision.<key>=... adds others)
  num_hidden_layers: 2     # the preset's 2 (with model.vision_window, how far a token sees)
  hidden_size: 128         # the preset's 96
  intermediate_size: 512   # the preset's 192
  image_size: 168          # input size: image_size // 14 patches a side (168: 12 x 12; the preset's 112: 8 x 8)
llm:                       # LM shape over the preset's (null: the preset's 128 wide, 256 MLP, 3 layers;
  hidden_size: null        # +llm.<key>=... adds other Qwen2Config fields, e.g. num_attention_heads)
  intermediate_size: null
  num_hidden_layers: null
model:                     # backend settings over the preset's (null: the preset's)
  vision_window: 1         # int: tower attention within that many patch rows / columns (0: each patch alone;
                           # 1 with 2 layers: a token sees the 5 x 5 patches around it)
  num_history: 1           # memory frames a call (the preset's 4; the shipped agent's 1: ~0.7x the update time of 2)
init: null                 # a checkpoint folder to fine-tune (with the preset's backend settings); null: random init
seed: 0
out: zoo/streamvln_zoo_miniworld
stages:                    # curriculum, in order: episodes from the train split of each style; an entry may
  - {style: goal, episodes: 1600}  # also set success_distance and max_steps (e.g. r2r: 3.0, 250), bc_epochs,
                                   # dagger_rounds, dagger_episodes, dagger_steps (0 updates: rollouts only)
replay: false              # true: a stage also trains on every earlier stage's rollouts (against forgetting)
chunk: 4                   # expert actions per call (StreamVLN decodes 4)
teacher_stop: 0.5          # the teacher stops this close to the goal (inside success_distance)
dagger_stop: null          # in DAgger rollouts the teacher stops this close instead (null: teacher_stop)
teacher_approach: field    # field: the distance field's way to the goal point all along (the shipped agent's);
                           # object: head for the goal object while it is in view (Teacher; tried: BENCHMARKS.md)
max_steps: 120             # per training rollout and held-out check (the teacher needs ~26 on goal episodes;
                           # a stage may set its own)
success_distance: 1.0      # for the held-out checks during training (goal episodes are 3-6 m)
bc_epochs: 1               # passes over the expert rollouts
dagger_rounds: 3
dagger_episodes: 300
dagger_steps: 425          # updates per DAgger round, on the union of all rollouts so far
beta: 0.3                  # expert's share of executed actions in DAgger rollouts
prune_fraction: 0.5        # share of training calls that see only some patches per frame (at their unpruned
prune_ratios: [0.8, 0.9]   # positions): the goal object's patches, then random ones, at one of these ratios
rollout_views: 0.3         # share of DAgger rollouts in which the agent acts on such views in every call (so the
                           # teacher labels the states an agent seeing few tokens reaches)
stop_weight: 1.0           # loss weight of the target tokens of chunks that end in STOP (1: the shipped agent's)
batch_size: 64             # samples per update (BC runs bc_epochs x its samples / batch_size updates)
ema: 0.0                   # > 0: DAgger rollouts, held-out checks and the saved weights use an exponential moving
                           # average of the weights, this decay per update (0: the trained weights, the shipped agent's)
lm_split: 2                # LM passes per batch: a new pass for calls under 1/lm_split of its longest (the shipped agent's;
                           # ~1.35x faster updates than .inf, one padded pass, with the same losses up to float rounding)
lm_last_layer: targets     # where the LM's last layer runs: all (every position) | targets (only at the target positions
                           # the loss reads, the shipped agent's: ~1.2x faster updates, the same math up to float rounding)
update_procs: 2            # processes that share each update's batch, one torch thread each (1: this process on `threads`;
                           # 2 on 2 cores, the shipped agent's: ~1.15x faster updates, the same loss up to float rounding)
memory_grad: true          # gradients through the tower's features of the memory frames (true: the shipped agent's;
                           # false: only the current frame's, ~1.2x faster updates, but in both runs so far the agent's
                           # oracle - random gap collapsed, +11 and -1 SR points: not for benchmark agents, BENCHMARKS.md)
lr: 1.0e-3
weight_decay: 0.01
eval_episodes: 300         # held-out episodes per check
eval_skip: 300             # held-out checks on val_unseen episodes after these (zoo_sanity, Table I use them)
keep: best                 # best: save the best held-out round's weights (ties: the later); last: every round's
threads: 2                 # torch threads of the training process
workers: 2                 # processes for rollouts and held-out checks (one thread each); 1: in this process
device: cpu                # training device (rollout workers always run on the CPU)
max_minutes: 88            # this process's wall-clock budget: updates stop at it; no DAgger round starts that could
                           # not collect in time
resume: false              # true: go on from the last held-out check of the run in `out` (its resume.pt; same settings,
                           # up to out, max_minutes, logger, workers, threads, device)
logger:
  project: stprune-zoo

hydra:
  run:
    dir: ${out}
  job:
    chdir: false
  output_subdir: null
