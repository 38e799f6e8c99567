"""The runner library: node graph, scenarios, experiments, campaigns, identification, tuning.

No argparse and no exit codes here; the command-line tools in cli/ call it.
"""
