# @package _global_
# The shipped zoo agent on the embedded benchmark as Table I runs it:
#   python eval/run.py +experiment=zoo_agent pruner=sparsevlm ratio=0.9
# Its LM has 3 decoder layers, so the in-LLM pruners that prune after several layers (SparseVLM, PDrop,
# MustDrop; upstream 32 layers) prune after layers 0 and 1, those that prune after one layer (PruneVid, HoliTom)
# after layer 1, and keep the kept tokens' positions; DyCoke's decode-time KV selection acts from layer 2 (upstream 3).
defaults:
  - override /model: streamvln
  - override /dataset: miniworld_goal
  - override /env: miniworld

model:
  checkpoint: zoo/streamvln_zoo_miniworld
in_llm:                 # read by conf/pruner/sparsevlm.yaml, pdrop.yaml, mustdrop.yaml, prunevid.yaml, holitom.yaml, dycoke.yaml
  layers: [0, 1]
  layer: 1
  renumber: false
  decode_layer: 2
