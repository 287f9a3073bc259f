"""Results analysis: Table I from run folders (`tables`), Figure 1 (`figures`), how episodes fail (`failures`),
how much of the goal object a pruner keeps (`coverage`) and kept-token maps (`tokens`). The command-line
leaves are `tools/collect.py`, `figures.py`, `failures.py`, `goal_coverage.py` and `visualize_tokens.py`."""
