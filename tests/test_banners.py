"""No dependency prints a banner through us: the legacy ``gym`` notice is silenced, nothing else.

``gym`` is installed only as d3rlpy's dependency (the ``peers`` extra), but
stable-baselines3 and d3rlpy import it whenever it is installed, and its
first import prints "Gym has been unmaintained since 2022 ..." on standard
error: every command that fitted continuous RECO or a d3rlpy agent showed
it. The imports run in a fresh interpreter (the banner is printed once per
process).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="default")
BANNER = "Gym has been unmaintained"

needs_gym = pytest.mark.skipif(
    importlib.util.find_spec("gym") is None
    or importlib.util.find_spec("stable_baselines3") is None,
    reason="the banner comes from the legacy gym package (peers extra) and stable-baselines3",
)


def _fresh(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )


@needs_gym
def test_the_banner_is_printed_by_importing_stable_baselines3_alone():
    """The premise: without the toolkit's import path the banner is there (else the next test proves nothing)."""
    proc = _fresh("import stable_baselines3")
    assert proc.returncode == 0, proc.stderr
    assert BANNER in proc.stderr


@needs_gym
def test_importing_stable_baselines3_and_d3rlpy_through_the_toolkit_prints_nothing():
    proc = _fresh(
        """
        import warnings
        warnings.simplefilter("default")
        from factored_reco.continuous._mlp import require
        from factored_reco.continuous.simulator import make_recovery_vec_env
        require("stable_baselines3").PPO
        from factored_reco.baselines import peers
        if peers.available():
            peers.require()
        import stable_baselines3.common.utils as utils
        utils.get_system_info(print_info=False)   # imports gym again: cached, silent
        import gym_notices.notices as table
        assert table.notices, "the notice table was not restored"
        print("done")
        """
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "done"
    assert proc.stderr == ""
