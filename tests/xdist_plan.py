"""How ``make test`` spreads the suite over the machine's cores (pytest-xdist, ``--dist loadgroup``).

Each test module is one group, so its module-scoped fixtures (a Ray cluster, a trained zoo, a
running site) are built once, on one worker, and its tests keep their file order (the Ray
tests' node-kill test relies on it). A few long parametrized tests, listed in :data:`SPLIT`,
are not grouped: each case is a unit of its own and the cases run side by side. Units start
longest first (:data:`FIRST`, then the rest in file order) — with ``--no-loadscope-reorder``
xdist keeps this order — so that the last unit to finish is a short one.

Without ``-n`` (a plain ``pytest``) this changes nothing but the order.
"""

from __future__ import annotations

import pytest

#: Tests whose parametrized cases are scheduled one by one (node id prefixes).
SPLIT = (
    "tests/test_chunked.py::test_correctness_bar_on_the_scripted_demo_data",
)
#: Node id prefixes of the longest units, in the order they start (measured with
#: ``--durations``: the README's make-test row).
FIRST = (
    "tests/test_demo_job.py::test_demo_builds_a_zoo_sweeps_retrains_and_audits",
    "tests/test_chunked.py::test_correctness_bar_on_the_scripted_demo_data",
    "tests/test_ray_cluster.py",
    "tests/test_zoo_hostile.py",
    "tests/test_site_browser_submit.py",
    "tests/test_site_browser.py",
    "tests/test_site_worker.py",
    "tests/test_site_workers_supervision.py",
    "tests/test_hostile_cli.py",
    "tests/test_sweep.py",
)


def _rank(nodeid: str) -> int:
    for i, prefix in enumerate(FIRST):
        if nodeid.startswith(prefix):
            return i
    return len(FIRST)


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group every test by its module (but :data:`SPLIT`) and put :data:`FIRST` first."""
    for item in items if config.pluginmanager.hasplugin("xdist") else ():
        if not item.nodeid.startswith(SPLIT):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    order = {item.nodeid: i for i, item in enumerate(items)}
    items.sort(key=lambda item: (_rank(item.nodeid), order[item.nodeid]))
