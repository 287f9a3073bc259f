# Sweeps on a SLURM cluster, one job per (pruner, ratio):
#   pip install -e ".[slurm]"
#   python eval/run.py -m hydra/launcher=slurm hydra.launcher.partition=<partition> \
#       model.checkpoint=/path/to/StreamVLN model.device=cuda model.dtype=bfloat16 env=habitat dataset=r2r \
#       pruner=ours,vispruner,divprune,sparsevlm ratio=0.7,0.8,0.9
# Each job writes its own ${pruner.name}_r${ratio} folder of the sweep; a rerun of the sweep resumes every job.
defaults:
  - submitit_slurm

partition: null
timeout_min: 1440
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
array_parallelism: 12
name: stprune_${run_name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
