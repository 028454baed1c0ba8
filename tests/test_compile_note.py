"""The compile line of long stages (vpcalib.core.compile_note)."""
import io

from vpcalib.core.compile_note import compile_notice


def test_line_until_the_program_is_known_compiled_then_silent(tmp_path):
    out = io.StringIO()
    done = compile_notice("solver", "minimize_batch 64", stream=out, cache_dir=str(tmp_path))
    assert out.getvalue() == "compiling the solver (first run only) …\n"
    # not compiled yet (the call has not finished): still shown
    compile_notice("solver", "minimize_batch 64", stream=out, cache_dir=str(tmp_path))
    assert out.getvalue().count("compiling") == 2
    done()
    out = io.StringIO()
    compile_notice("solver", "minimize_batch 64", stream=out, cache_dir=str(tmp_path))()
    assert out.getvalue() == ""
    # another program (another shape or setting) has its own marker
    compile_notice("solver", "minimize_batch 8", stream=out, cache_dir=str(tmp_path))
    assert out.getvalue() == "compiling the solver (first run only) …\n"


def test_without_a_persistent_cache_always_shown_and_not_first_run_only(tmp_path):
    for _ in range(2):
        out = io.StringIO()
        compile_notice("sampler", "k", stream=out, cache_dir="")()
        assert out.getvalue() == "compiling the sampler …\n"


def test_unwritable_cache_loses_only_the_note(tmp_path):
    # a cache path below a plain file cannot be created by anyone (root included,
    # unlike a chmod-ed folder), so done() must swallow the error
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    for _ in range(2):
        out = io.StringIO()
        compile_notice("solver", "k", stream=out, cache_dir=str(blocker / "cache"))()   # no exception
        assert out.getvalue() == "compiling the solver (first run only) …\n"   # no marker was written
