"""The evaluation app: one Hydra command per experiment.

    python eval/run.py pruner=ours ratio=0.9
    python eval/run.py -m pruner=ours,vispruner,divprune,sparsevlm ratio=0.7,0.8,0.9
    python eval/run.py +experiment=embedded_table1 -m

Runs `eval.loop.evaluate` in the run folder and prints its SR and SPL, next to the unpruned and random rows
of the same agent and episodes where `results/` holds them; a job that fails writes `failed.txt` there and, in a sweep,
the other jobs go on.
"""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from eval.analysis.reference import comparison
from eval.distributed import rank_and_world
from eval.loop import evaluate
from eval.paths import ROOT


@hydra.main(config_path=str(ROOT / "conf"), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    try:
        summary = evaluate(cfg, out)
        print(f"{out}: SR {summary.get('success', 0):.1f} SPL {summary.get('spl', 0):.1f}")
        lines = comparison(cfg, summary, out) if rank_and_world()[0] == 0 else []
        if lines:
            print("\n".join(lines))
    except Exception as err:
        (out / "failed.txt").write_text(traceback.format_exc())
        if HydraConfig.get().mode.name == "MULTIRUN":
            print(f"{out}: failed, see {out / 'failed.txt'}", file=sys.stderr)
        elif os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        else:  # one line; the trace is in failed.txt
            sys.exit(
                f"error: {type(err).__name__}: {err}  (traceback: {out / 'failed.txt'}; HYDRA_FULL_ERROR=1 prints it)"
            )


if __name__ == "__main__":
    main()
