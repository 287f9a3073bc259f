"""Evaluation: the experiment loop (`loop`, run by `eval/run.py`), environments (`envs`), datasets, metrics and
run records, results analysis (`analysis`) and deployment (`serving`)."""
