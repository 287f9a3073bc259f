"""Robot deployment server: one model, many navigation sessions over HTTP (FastAPI + uvicorn).

    python tools/serve.py pruner=ours ratio=0.9                 # http://127.0.0.1:8000, tiny StreamVLN
    python tools/serve.py model.checkpoint=/ckpt/StreamVLN model.device=cuda model.dtype=bfloat16 serve.port=8001

The library behind it (what it computes, reads and writes): `eval.serving.app`.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import hydra
import uvicorn
from omegaconf import DictConfig

from eval.paths import ROOT
from eval.serving.app import build_app, describe, log


@hydra.main(config_path=str(ROOT / "conf"), config_name="serve", version_base="1.3")
def main(cfg: DictConfig) -> None:
    api, options = build_app(cfg)
    if options.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s: reachable from the network, with no authentication", options.host)
    print(f"serving {json.dumps(describe(cfg))} with {json.dumps(asdict(options))}", flush=True)
    uvicorn.run(api, host=options.host, port=options.port, log_level=options.log_level)


if __name__ == "__main__":
    main()
