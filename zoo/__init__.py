"""The model zoo: the embedded benchmark's trained agent (`streamvln_zoo_miniworld/`, a checkpoint folder) and
the code that makes it: the trainer (`zoo.trainer`), its teacher (`zoo.teacher`), the goal-object oracle
(`zoo.oracle`) and the sanity check that the agent can rank pruners (`zoo.sanity`)."""
