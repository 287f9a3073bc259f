# @package _global_
# NaVILA on R2R-CE val_unseen as its authors evaluate it: float16 (their loader, llava/model/builder.py), on a
# GPU; the checkpoint folder is yours:
#   python eval/run.py +experiment=navila_r2r model.checkpoint=/ckpt/navila-llama3-8b-8f pruner=ours ratio=0.9
# The authors ran habitat-sim / habitat-lab 0.1.7; this env is 0.2.4 (docs/habitat_gpu.md, "Protocol notes").
defaults:
  - override /model: navila
  - override /dataset: r2r
  - override /env: habitat

model:
  dtype: float16
  device: cuda
