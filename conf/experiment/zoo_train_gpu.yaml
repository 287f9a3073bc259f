# @package _global_
# The zoo agent's training recipe (conf/train_zoo.yaml) scaled for a 1-GPU box with >= 8 CPU cores, under
# 10 minutes there:
#   python tools/train_zoo.py +experiment=zoo_train_gpu out=outputs/zoo_gpu
# Same data, curriculum and number of sample passes: batches 4x as large (lr x2), a quarter of the DAgger
# updates, the update in the training process on the GPU, rollouts and held-out checks in one CPU process
# per core but two. A CPU dry run of the mechanics: ... +experiment=zoo_train_gpu device=cpu dagger_rounds=1
device: cuda
workers: auto
update_procs: 1
batch_size: 256
lr: 2.0e-3
dagger_steps: 106
max_minutes: 8
