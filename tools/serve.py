"""Robot deployment server: one model, many navigation sessions over HTTP (FastAPI + uvicorn).

    python tools/serve.py pruner=ours ratio=0.9                 # http://127.0.0.1:8000, tiny StreamVLN
    python tools/serve.py model.checkpoint=/ckpt/StreamVLN model.device=cuda model.dtype=bfloat16 serve.port=8001

The config is `conf/serve.yaml`: every group and key of `eval/run.py`'s `conf/config.yaml` plus `serve`.

    POST   /sessions              {"instruction": "...", "mode": "chunk" | "step"} -> {"session_id", ...}
    POST   /sessions/{id}/step    PNG / JPEG bytes (Content-Type image/png, image/jpeg or
                                  application/octet-stream) or JSON {"image": base64, "depth": base64
                                  PNG, "pose": 4 x 4} -> {"actions", "action_names", "latency_ms", ...}
    DELETE /sessions/{id}
    GET    /health                model, pruner, ratio, device, sessions

Actions are VLN-CE ids (0 STOP, 1 FORWARD 0.25 m, 2 LEFT 15 deg, 3 RIGHT 15 deg). All sessions share
the model; its use is serialised by one lock and each session swaps its own episode state in
(`eval.serving.agent`). Bad requests get a 4xx with a one-line `detail`; idle sessions are freed.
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
