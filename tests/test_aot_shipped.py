"""The table solver's export shipped in the package (vpcalib/data/programs): current, used, the same numbers."""
import json

import numpy as np

from vpcalib.core import aot
from vpcalib.core._jax import jax
from vpcalib.core.batch import pad_rows
from vpcalib.core.chords import analyse, load_library, stack_targets
from vpcalib.core.solve import minimize_batch
from vpcalib.core.table import BATCH, solve_positions


def _manifest() -> dict:
    return json.loads((aot.SHIPPED / "manifest.json").read_text())


def _versions() -> dict:
    import jaxlib

    from vpcalib import __version__

    return {"vpcalib": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": np.__version__, "backend": jax.default_backend(),
            "x64": bool(jax.config.jax_enable_x64)}


def test_the_shipped_programs_match_the_core_sources():
    m = _manifest()
    assert m["core_digest"] == aot.source_digest(aot.CORE), (
        "vpcalib/core changed since the shipped programs were made: run `python scripts/ship_programs.py`")
    assert m["programs"] and all((aot.SHIPPED / p).is_file() for p in m["programs"])
    assert sorted(p.name for p in aot.SHIPPED.glob("*.jaxexport")) == sorted(m["programs"])


def test_a_cold_table_solve_reads_the_shipped_solver_and_gets_the_traced_numbers(tmp_path, neck, hand,
                                                                                 paper_params):
    analyses = [analyse(p, neck) for p in load_library("builtin")]
    old = jax.config.jax_compilation_cache_dir
    aot.clear()
    before = aot.stats()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))  # an empty cache: a cold start
    try:
        got = solve_positions(analyses, paper_params, hand)
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
        aot.clear()
    after = aot.stats()
    # In the environment the programs were made in, the solver is read, not traced; in
    # another (other JAX or NumPy versions) it is traced as before: never a mismatched program.
    same_env = _manifest()["versions"] == _versions()
    assert after["shipped"] - before["shipped"] == (1 if same_env else 0)
    assert after["exported"] - before["exported"] == (0 if same_env else 1)
    ok = [a.targets for a in analyses if a.targets is not None]
    assert len(ok) <= BATCH
    direct = minimize_batch(paper_params, stack_targets(pad_rows(ok, BATCH)), hand)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(direct)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:len(ok)])


def test_a_stage_class_passed_to_a_core_function_keys_on_the_whole_package():
    """A core function's program depends only on core's sources unless an argument's node type or
    a static argument is defined outside core (then it is traced too)."""
    from dataclasses import dataclass

    from vpcalib.core.params import paper

    @dataclass(frozen=True)
    class StageStatic:                      # as if defined in a stage package
        k: int = 1

    StageStatic.__module__ = "vpcalib.measure.something"
    _, core_tree = jax.tree_util.tree_flatten((paper(), np.zeros(3)))
    assert aot.sources_of(minimize_batch, core_tree, {"solver": 3}) == aot.CORE
    assert aot.sources_of(minimize_batch, core_tree, {"s": StageStatic()}) != aot.CORE
    assert aot.sources_of(lambda x: x, core_tree, {}) != aot.CORE          # not a core function
