# python eval/run.py pruner=ours ratio=0.9          (one run)
# python eval/run.py -m pruner=ours,divprune ratio=0.7,0.8,0.9   (a sweep, one folder per job)
# python eval/run.py +experiment=zoo_agent pruner=pdrop ratio=0.9  (a named recipe: conf/experiment/)
defaults:
  - model: streamvln
  - pruner: ours
  - dataset: miniworld_goal
  - env: miniworld
  - logger: wandb
  - paths: default
  - _self_

ratio: 0.9        # fraction of visual tokens removed, in [0, 1)
keep: null        # explicit kept tokens per frame (overrides ratio), e.g. 218 / 146 / 72
seed: 0
limit: null       # the first N episodes (null: all)
start_over: false # true: discard the run folder's records first (a resume under other settings is refused)
out_dir: ${paths.output_dir}
eval:
  workers: auto   # episodes in parallel processes: auto = one per core on a CPU (as many as memory holds), 1 on a GPU
  threads: auto   # torch (and CPU renderer) threads per process: auto = the cores left to each; workers x threads <= cores

run_group: ${run_group:${dataset.name},${oc.select:dataset.split,null},${env.name},${model.name},${oc.select:model.checkpoint,null},${oc.select:model.preset,null}}
run_name: ${run_name:${pruner.name},${ratio},${keep}}

hydra:
  run:
    dir: ${out_dir}/${run_group}/${run_name}  # e.g. outputs/miniworld_goal-val_unseen-miniworld/streamvln-streamvln_zoo_miniworld/ours_r0.9
  sweep:  # one timestamped folder per sweep, one folder per job in it
    dir: ${out_dir}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${pruner.name}_r${ratio}
  job:
    chdir: false
