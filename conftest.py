"""Collection settings for the whole tree (the doctests of factored_reco/ and tests/)."""

import importlib.util

# the compiled kernels import numba: without it (an install without the jit extra and
# without pomegranate's dependencies) their doctests cannot be collected; the solvers
# fall back to numpy, which tests/test_kernel.py checks
collect_ignore = (
    []
    if importlib.util.find_spec("numba")
    else [
        "factored_reco/recovery/_kernel.py",
        "factored_reco/recovery/_bfs_kernel.py",
        "factored_reco/experiments/_rollout_kernel.py",
        "factored_reco/baselines/_fbrl_kernel.py",
        "factored_reco/recovery/_lanes.py",
    ]
)
