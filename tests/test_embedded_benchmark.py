import csv
import json

import pytest
import yaml
from rendering import skip_unless_miniworld_renders
from scripts import script

BENCHMARK = script("embedded_benchmark")
evaluations, main, parse, summaries = (BENCHMARK[k] for k in ("evaluations", "main", "parse", "summaries"))


def test_the_runs_are_unpruned_then_every_pruner_at_every_ratio_into_named_folders(tmp_path):
    args = parse(["--runs", str(tmp_path), "--checkpoint", "ckpt", "--episodes", "7"])
    runs = evaluations(args)
    assert len(runs) == 1 + 21 * 3 and runs[0][0] == "none_r0" and runs[1][0] == "ours_r0.7"
    names = [name for name, _ in runs]
    assert len(set(names)) == len(names) and "ours_semantics_only_r0.9" in names
    for name, command in runs:
        pruner, ratio = name.rsplit("_r", 1)
        assert f"pruner={pruner}" in command and f"ratio={ratio}" in command  # hydra names the folder so
        assert {"+experiment=embedded_table1", "model.checkpoint=ckpt", "dataset.count=7"} <= set(command)
        assert f"out_dir={tmp_path}" in command
    steps = dict(summaries(args))
    assert list(steps) == ["table", "failures", "coverage", "efficiency", "figures"]
    assert steps["table"][-2:] == ["--paired", "random"]
    assert "--paired" not in dict(summaries(parse(["--pruners", "ours"])))["table"]
    assert {"--paths", f"{tmp_path}/none_r0", "--episodes", "7", "0.8"} <= set(steps["coverage"])
    assert (
        "pruners=[none,ours,sparsevlm,divprune,vispruner,fastv,visionzip,tome,pdrop,random,ours_diversity_only,"
        "ours_semantics_only,ours_merge,ours_attention,fastervlm,cdpruner,dycoke,fastvid,prunevid,holitom,mustdrop,dart]"
        in steps["efficiency"]
    )
    assert {"pruner_args.sparsevlm.layers=[0,1]", "+pruner_args.pdrop.renumber=false"} <= set(steps["efficiency"])
    assert "+pruner_args.dycoke.kv_layer=2" in steps["efficiency"]  # DyCoke's decode-time selection: from layer 2
    two_stage = {"pruner_args.mustdrop.llm_layers=[0,1]", "+pruner_args.mustdrop.renumber=false"}
    assert two_stage | {"pruner_args.prunevid.llm_layer=1", "pruner_args.holitom.llm_layer=1"} <= set(
        steps["efficiency"]
    )


def test_the_experiment_gives_the_in_llm_pruners_the_zoo_agents_layers():
    from hydra import compose, initialize_config_dir

    from eval.paths import ROOT

    upstream = {"sparsevlm": [2, 6, 15], "pdrop": [7, 15, 23]}
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for pruner, layer in {"prunevid": 10, "holitom": 17}.items():
            cfg = compose("config", overrides=["+experiment=embedded_table1", f"pruner={pruner}"])
            assert (cfg.pruner.llm_layer, compose("config", overrides=[f"pruner={pruner}"]).pruner.llm_layer) == (
                1,
                layer,
            )
        cfg = compose("config", overrides=["+experiment=embedded_table1", "pruner=mustdrop"])
        assert (list(cfg.pruner.llm_layers), cfg.pruner.renumber) == ([0, 1], False)
        assert list(compose("config", overrides=["pruner=mustdrop"]).pruner.llm_layers) == [2, 6, 10, 14]
        for pruner, layers in upstream.items():
            cfg = compose("config", overrides=["+experiment=embedded_table1", f"pruner={pruner}"])
            assert (list(cfg.pruner.layers), cfg.pruner.renumber, cfg.logger.name) == ([0, 1], False, "none")
            assert (cfg.model.checkpoint, cfg.dataset.name) == ("zoo/streamvln_zoo_miniworld", "miniworld_goal")
            plain = compose("config", overrides=[f"pruner={pruner}"])
            assert (list(plain.pruner.layers), plain.pruner.renumber) == (layers, True)


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["--pruners", "ours", "divprun"],
            "unknown --pruners ['divprun'] (the unpruned run always comes first); valid: cdpruner, dart, divprune,",
        ),
        (["--pruners", "none"], "unknown --pruners ['none']"),
        (["--ratios", "0.9", "1.0"], "--ratios must lie in [0, 1), got [0.9, 1.0]"),
        (["--jobs", "0"], "--jobs must be >= 1, got 0"),
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    ],
)
def test_bad_arguments_name_the_argument_and_the_valid_values(argv, message, capsys):
    with pytest.raises(SystemExit):
        parse(argv)
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_the_benchmark_writes_every_table_and_figure(tmp_path):
    skip_unless_miniworld_renders()
    runs, out = tmp_path / "runs", tmp_path / "results"
    argv = ["--runs", str(runs), "--out", str(out), "--episodes", "1", "--pruners", "ours", "--ratios", "0.9"]
    assert main(argv) == 0
    with open(out / "table1.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["method"], r["ratio"]) for r in rows} >= {("none", "0.0"), ("ours", "0.9")}
    for name in ("table1.md", "failures.md", "efficiency.csv", "fig1a_spl_vs_ratio.png", "fig1b_fps_vs_spl.png"):
        assert (out / name).stat().st_size > 0, name
    recipe = yaml.safe_load((out / "recipe.yaml").read_text())
    assert (recipe["model"]["checkpoint"], recipe["dataset"]["count"], recipe["env"]["max_steps"]) == (
        "zoo/streamvln_zoo_miniworld", 1, 120)  # fmt: skip
    records = (runs / "ours_r0.9" / "episodes.jsonl").read_text().splitlines()
    assert len(records) == 1 and json.loads(records[0])["episode_id"]
    assert (runs / "logs" / "ours_r0.9.log").exists() and (runs / "logs" / "efficiency.log").exists()
    assert {p.name for p in out.iterdir()} == {
        f"{stem}.{ext}" for stem in ("table1", "failures", "efficiency") for ext in ("md", "csv", "tex")
    } - {"failures.tex"} | {"goal_coverage.md", "recipe.yaml"} | {
        f"fig1{x}.{ext}" for x in ("a_spl_vs_ratio", "b_fps_vs_spl") for ext in ("png", "pdf")
    }
