# @package _global_
# The embedded Table I: the zoo agent unpruned (pruner=none ratio=0), then every method at every ratio, on the
# same 300 held-out goal episodes. `python tools/embedded_benchmark.py` runs these jobs two at a time (one
# torch thread each; resumable) and then writes every table and figure; as a plain Hydra sweep:
#   python eval/run.py +experiment=embedded_table1 pruner=none ratio=0
#   python eval/run.py -m +experiment=embedded_table1
defaults:
  - zoo_agent

logger:
  name: none
out_dir: ${paths.output_dir}/embedded

hydra:
  sweeper:
    params:
      pruner: ours,sparsevlm,divprune,vispruner,fastv,visionzip,tome,pdrop,random,ours_diversity_only,ours_semantics_only,ours_merge,ours_attention,fastervlm,cdpruner,dycoke,fastvid,prunevid,holitom,mustdrop,dart
      ratio: 0.7,0.8,0.9
