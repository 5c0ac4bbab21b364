"""Model files for gymnasium tasks nobody wrote a model for, written from docs/model-format.md."""

LAKE = """\
[model]
name = "lake"
env = "FrozenLake-v1"
env_kwargs = { is_slippery = false }

[variables]
row = { size = 4 }
col = { size = 4 }

[actions]
names = ["left", "down", "right", "up"]

[dbn]
reward = ["row", "col"]
terminal = ["row", "col"]

[dbn.default]
row = ["row"]
col = ["col"]

[abstractions]
row = ["row"]
col = ["col"]
"""

CLIFF = """\
[model]
name = "cliff"
env = "CliffWalking-v1"

[variables]
row = { size = 4 }
col = { size = 12 }

[actions]
names = ["up", "right", "down", "left"]

[dbn.default]
row = ["row", "col"]
col = ["row", "col"]

[abstractions]
col = ["col"]
"""
