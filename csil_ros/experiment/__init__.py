"""The one-command experiment: every node as its own process, evaluation, a run folder."""
