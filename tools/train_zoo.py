"""Train the model-zoo agent: the StreamVLN architecture (`model.preset=zoo_miniworld`) on the embedded
MiniWorld benchmark, by behaviour cloning of the shortest-path expert and DAgger rounds.

    python tools/train_zoo.py                      # conf/train_zoo.yaml
    python tools/train_zoo.py stages='[{style: goal, episodes: 50}]' dagger_rounds=1 max_minutes=5
    python tools/train_zoo.py 'stages=[{style: goal, episodes: 800}, {style: r2r, episodes: 300,
        success_distance: 3.0, max_steps: 250}]'     # a stage's own success radius and step limit

The library behind it (what it computes, reads and writes): `zoo.trainer`.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from eval.paths import ROOT
from zoo.trainer import train


@hydra.main(config_path=str(ROOT / "conf"), config_name="train_zoo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out) if Path(cfg.out).is_absolute() else ROOT / cfg.out
    out.mkdir(parents=True, exist_ok=True)
    report = train(cfg, out)
    for s in report["stages"]:
        print(s["style"], "SR per round:", [round(r["success"], 1) for r in s["eval"]])


if __name__ == "__main__":
    main()
