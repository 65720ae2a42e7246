"""
Stable-Baselines3's own tests with the package's algorithms in SAC's place.

The ``upstream_test_*.py`` files are SB3 2.9.2's test files (MIT licence, see LICENSE), unchanged but for one line:
they import ``SAC`` from ``sb3_upstream_algorithm``. Each file is collected once per algorithm of ``ALGORITHMS``,
with that module's ``SAC`` bound to the algorithm, under the node ``<file>::<algorithm>``. Of each file only the
cases that SAC runs upstream are kept: those parametrised with ``SAC``, and the unparametrised ones whose code names
``SAC``; the cases of the other SB3 algorithms are deselected.

Exclusions (``EXCLUDED``, skipped with the reason): for ``CrossQCQL``, which has no target network by design, the
cases that read ``model.critic_target`` (``test_features_extractor_target_net`` and three train/eval-mode cases;
``SimplifiedQ`` without demonstrations keeps SAC's target critic, so it runs them), and the two save/load cases that
fill every state-dict entry with ``th.rand_like``, which fails on batch renormalisation's integer step counter
(sb3-contrib's CrossQ fails them the same way).

``SimplifiedQ`` runs all the files; the baselines run ``BASELINE_FILES``, a cheaper subset that covers what their
presets change (target critic, LayerNorm and batch renormalisation in the critic, DR3's regulariser): saving and
loading, callbacks, train/eval mode and determinism (to fit CI's time budget). ``SB3_UPSTREAM_ALGOS=all`` runs
every file for every algorithm (``SB3_UPSTREAM_ALGOS=cql,dr3`` selects algorithms).
"""

from __future__ import annotations

import importlib.util
import inspect
import os
import sys
import types
from pathlib import Path
from typing import Any

import cloudpickle
import pytest
from sb3_contrib import CrossQ
from stable_baselines3 import SAC

from sb3_simplified_q import CQL, DR3, SACLN, CrossQCQL, SimplifiedQ

ALGORITHMS: dict[str, type] = {
    "simplified_q": SimplifiedQ,
    "cql": CQL,
    "dr3": DR3,
    "sac_ln": SACLN,
    "crossq_cql": CrossQCQL,
}
#: SB3's SAC and sb3-contrib's CrossQ, for reference runs only (``SB3_UPSTREAM_ALGOS=sac``): the same cases
REFERENCE: dict[str, type] = {"sac": SAC, "crossq": CrossQ}
#: ``SimplifiedQ`` without demonstrations (SB3's tests have none) keeps SAC's target critic (``use_target_network="auto"``)
NO_TARGET_NETWORK = ("crossq_cql",)
#: What the baselines' presets change is the critic (target critic and polyak updates, LayerNorm, batch
#: renormalisation, DR3's term): these files exercise it; the actor and policy classes are SimplifiedQ's
BASELINE_FILES = (
    "upstream_test_save_load.py",
    "upstream_test_callbacks.py",
    "upstream_test_train_eval_mode.py",
    "upstream_test_deterministic.py",
)
#: (file, test name) -> (the algorithms that skip it, why)
_CRITIC_TARGET = (NO_TARGET_NETWORK, "no target network by design: the test reads model.critic_target")
_RAND_LIKE = "batch renormalisation has an integer step counter: the test draws th.rand_like of every state-dict entry"
EXCLUDED: dict[tuple[str, str], tuple[tuple[str, ...], str]] = {
    ("upstream_test_cnn.py", "test_features_extractor_target_net"): (
        NO_TARGET_NETWORK,
        "no target network by design: the test compares critic and critic_target",
    ),
    ("upstream_test_train_eval_mode.py", "test_sac_train_with_batch_norm"): _CRITIC_TARGET,
    ("upstream_test_train_eval_mode.py", "test_offpolicy_collect_rollout_batch_norm"): _CRITIC_TARGET,
    ("upstream_test_train_eval_mode.py", "test_predict_with_dropout_batch_norm"): _CRITIC_TARGET,
    # th.rand_like of every state-dict entry fails on batch renormalisation's integer step counter (torch's BatchNorm
    # has one too); sb3-contrib's CrossQ fails these cases the same way (SB3_UPSTREAM_ALGOS=crossq)
    ("upstream_test_save_load.py", "test_save_load"): (("crossq_cql",), _RAND_LIKE),
    ("upstream_test_save_load.py", "test_save_load_policy"): (("crossq_cql",), _RAND_LIKE),
}


def selected_algorithms(file_name: str) -> list[str]:
    """The algorithms that run a vendored file (``SB3_UPSTREAM_ALGOS`` overrides the default selection)."""
    chosen = os.environ.get("SB3_UPSTREAM_ALGOS", "")
    if chosen == "all":
        return list(ALGORITHMS)
    if chosen:
        unknown = set(chosen.split(",")) - set(ALGORITHMS) - set(REFERENCE)
        if unknown:
            raise pytest.UsageError(
                f"SB3_UPSTREAM_ALGOS: unknown algorithms {sorted(unknown)}, expected some of {[*ALGORITHMS, *REFERENCE]}"
            )
        return chosen.split(",")
    return ["simplified_q"] + ([name for name in ALGORITHMS if name != "simplified_q"] if file_name in BASELINE_FILES else [])


def algorithm_class(name: str) -> type:
    """:return: The class run under a name of ``ALGORITHMS`` or ``REFERENCE``"""
    return ALGORITHMS.get(name) or REFERENCE[name]


class AlgorithmModule(pytest.Module):
    """A vendored file imported with ``SAC`` bound to one algorithm."""

    algorithm: str

    def _getobj(self) -> types.ModuleType:
        name = f"sb3_upstream.{self.path.stem}.{self.algorithm}"
        if name in sys.modules:
            return sys.modules[name]
        binding = types.ModuleType("sb3_upstream_algorithm")
        binding.SAC = algorithm_class(self.algorithm)  # type: ignore[attr-defined]
        spec = importlib.util.spec_from_file_location(name, self.path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        previous = sys.modules.get("sb3_upstream_algorithm")
        sys.modules["sb3_upstream_algorithm"] = binding
        try:
            spec.loader.exec_module(module)
        finally:
            if previous is None:
                sys.modules.pop("sb3_upstream_algorithm", None)
            else:
                sys.modules["sb3_upstream_algorithm"] = previous
        sys.modules[name] = module
        # The module cannot be imported by name: env factories sent to SubprocVecEnv workers travel by value
        cloudpickle.register_pickle_by_value(module)
        return module


class UpstreamFile(pytest.File):
    """A vendored file: one module per algorithm."""

    def collect(self) -> list[AlgorithmModule]:
        modules = []
        for algorithm in selected_algorithms(self.path.name):
            module = AlgorithmModule.from_parent(self, path=self.path, name=algorithm, nodeid=f"{self.nodeid}::{algorithm}")
            module.algorithm = algorithm
            modules.append(module)
        return modules


def _is_upstream(path: Path) -> bool:
    return path.name.startswith("upstream_test_") and path.suffix == ".py"


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    # (a file named on the command line goes through pytest_pycollect_makemodule instead)
    if _is_upstream(file_path) and not parent.session.isinitpath(file_path):
        return UpstreamFile.from_parent(parent, path=file_path)
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_pycollect_makemodule(module_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if _is_upstream(module_path):
        return UpstreamFile.from_parent(parent, path=module_path)
    return None


def _runs_with_sac(item: pytest.Function, algorithm: type) -> bool:
    """Whether SAC runs this case upstream: parametrised with SAC, or naming SAC without an algorithm parameter."""
    params: dict[str, Any] = getattr(getattr(item, "callspec", None), "params", {})
    classes = [value for value in params.values() if isinstance(value, type) and hasattr(value, "learn")]
    if classes:
        return algorithm in classes
    return "SAC" in inspect.getsource(item.function)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    kept, deselected = [], []
    for item in items:
        module = item.getparent(AlgorithmModule)
        if module is None:
            kept.append(item)
            continue
        assert isinstance(item, pytest.Function)
        if not _runs_with_sac(item, algorithm_class(module.algorithm)):
            deselected.append(item)
            continue
        excluded, reason = EXCLUDED.get((module.path.name, item.originalname), ((), ""))
        if module.algorithm in excluded:
            item.add_marker(pytest.mark.skip(reason=f"{module.algorithm}: {reason}"))
        kept.append(item)
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = kept
