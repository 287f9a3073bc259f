"""Train the model-zoo agent: the StreamVLN architecture (`model.preset=zoo_miniworld`) on the embedded
MiniWorld benchmark, by behaviour cloning of the shortest-path expert and DAgger rounds.

    python tools/train_zoo.py                      # conf/train_zoo.yaml
    python tools/train_zoo.py stages='[{style: goal, episodes: 50}]' dagger_rounds=1 max_minutes=5
    python tools/train_zoo.py 'stages=[{style: goal, episodes: 800}, {style: r2r, episodes: 300,
        success_distance: 3.0, max_steps: 250}]'     # a stage's own success radius and step limit

Every sample is one model call: the instruction, the call's memory frames and current frame, and as
target the expert's next `chunk` actions written as StreamVLN's action symbols followed by
`<|im_end|>`, scored with the next-token loss on those tokens only (the prompt is StreamVLN's, so the
trained agent runs through the same code path, and every pruner, as any backend). Curriculum: the
stages in order (e.g. single-room object goals, then R2R-like episodes); after behaviour cloning on
expert rollouts, each DAgger round rolls the current agent out (the expert's action executed with
probability `beta`), labels the visited call states with the expert's chunk and retrains on the
union; one cosine learning-rate cycle spans a stage's behaviour cloning and DAgger updates.
The teacher (`Teacher`) is the shortest-path expert made imitable: it stops well inside the success
radius and, on object goals, searches by turning left until the goal object has been in view.
Deterministic from `seed` on one machine (another CPU may round differently); writes the checkpoint
(StreamVLN release layout) and `train.json` (config, held-out checks with the updates run before each,
minutes in all and per phase) to `out`, curves to wandb (offline).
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
