# python tools/serve.py pruner=ours ratio=0.9 serve.port=8000     (the robot deployment server)
# The groups and top-level keys of config.yaml (model, pruner, ratio, keep, seed, ...) plus `serve`.
defaults:
  - config
  - _self_

serve:
  host: 127.0.0.1       # loopback only; 0.0.0.0 exposes the server to the network
  port: 8000
  mode: chunk           # chunk: the rest of the model's plan per frame | step: one action per frame (eval/run.py)
  idle_timeout_s: 300   # a session idle this long is freed
  max_sessions: 16
  max_steps: 500        # actions per session (VLN-CE's limit)
  max_body_mb: 16
  max_instruction_chars: 10000  # longer instructions get 422 (one would hold the shared model for its whole prefill)
  image_size: null      # [H, W] every frame must have; null: the session's first frame fixes it
  model_thread: true    # run steps off the event loop (/health answers during one); false: inline, one thread hop less
  log_level: info
  token: ${oc.env:STPRUNE_TOKEN,null}  # every request but a bare GET /health needs "Authorization: Bearer <token>";
                        # null: a random one per start, printed once (never off)
  allowed_hosts: []     # Host names accepted besides loopback and `host` (with a wildcard `host` and none named: any)
  allowed_origins: []   # browser origins allowed to call the server (none: every cross-origin request gets 403)

hydra:
  run:
    dir: ${out_dir}/serve
  output_subdir: null
