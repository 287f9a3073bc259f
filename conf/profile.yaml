# python profiling/run.py pruners=[none,ours,sparsevlm,divprune,vispruner] ratio=0.9
defaults:
  - model: streamvln
  - _self_

model:
  checkpoint: null         # the seeded preset (the zoo agent: model.checkpoint=zoo/streamvln_zoo_miniworld
                           # 'pruner_args.sparsevlm.layers=[0,1]': its LM has 3 layers)
pruners: [none, ours, sparsevlm, divprune, vispruner]
pruner_args:               # per-method settings for this model (the tiny LLM has 4 decoder layers)
  sparsevlm: {layers: [0, 1, 2]}
  pdrop: {layers: [0, 1, 2]}
  mustdrop: {llm_layers: [0, 1, 2]}
  prunevid: {llm_layer: 1}
  holitom: {llm_layer: 1}
ratio: 0.9
repeats: 5
warmup: 1
frames: miniworld          # miniworld (expert rollout) | random (seeded noise, where EGL is missing)
steps: 33                  # the measured call opens a window at step 32: its memory frames + current
decode_tokens: 4
seed: 0
out_dir: outputs/profile

hydra:
  run:
    dir: ${out_dir}
  job:
    chdir: false
