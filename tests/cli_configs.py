"""Configurations shared by the CLI's error tests, imported by name (``from cli_configs import
...``): pytest puts this folder on ``sys.path``."""

#: the smallest identification run the CLI accepts (1.5 s at 1 kHz, no GP restarts)
TINY_RUN = """[experiment]
name = "t"
tasks = ["identification"]
[simulation]
dt = 1e-3
[identification]
T = 1.5
[gp]
n_restarts = 0
"""
