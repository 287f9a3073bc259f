"""Robot deployment server: one model, many navigation sessions over HTTP (FastAPI + uvicorn).

    python tools/serve.py pruner=ours ratio=0.9                 # http://127.0.0.1:8000, prints its token
    python tools/serve.py model.checkpoint=/ckpt/StreamVLN model.device=cuda model.dtype=bfloat16 serve.port=8001
    STPRUNE_TOKEN=$(openssl rand -hex 24) python tools/serve.py  # the operator's own token

The library behind it (what it computes, reads and writes): `eval.serving.app`.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import hydra
import uvicorn
from omegaconf import DictConfig

from eval.distributed import set_threads, thread_plan
from eval.paths import ROOT
from eval.serving.app import LOOPBACK, build_app, describe, log


@hydra.main(config_path=str(ROOT / "conf"), config_name="serve", version_base="1.3")
def main(cfg: DictConfig) -> None:
    _, threads = thread_plan(1, cfg.eval.threads, str(cfg.model.device))
    set_threads(threads)  # once, at start-up: eval.threads (auto: every core) for the one model
    api, options = build_app(cfg)
    if options.host not in LOOPBACK:
        log.warning("serving on %s: reachable from the network; every client needs the token", options.host)
    shown = {k: v for k, v in asdict(options).items() if k != "token"}
    print(f"serving {json.dumps(describe(cfg))} with {json.dumps(shown)}", flush=True)
    print(f"http://{options.host}:{options.port}  token {api.state.token}", flush=True)
    print(f"clients: export STPRUNE_TOKEN={api.state.token}", flush=True)
    uvicorn.run(api, host=options.host, port=options.port, log_level=options.log_level)


if __name__ == "__main__":
    main()
