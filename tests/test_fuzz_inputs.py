"""Every parser of outside data, fuzzed (the fast subset; `python -m scripts.fuzz_inputs` is the
long run): each input is accepted or refused with the parser's own error, never anything else.
The saved corpus in tests/fuzz_corpus/ is replayed first, every run."""

import pytest

from scripts import fuzz_inputs

pytestmark = pytest.mark.slow

CASES = 150  # per parser, in CI; docs/reliability.md has the long run's 10 000


@pytest.mark.parametrize("name", sorted(fuzz_inputs.targets()))
def test_no_input_crashes_the_parser(name, tmp_path):
    target = fuzz_inputs.targets()[name]
    fuzz_inputs.run_hypothesis(target, CASES, tmp_path)
    assert target.counts["crashed"] == 0, "\n\n".join(target.crashes)
    assert sum(target.counts.values()) >= CASES
    assert target.counts["refused"] > 0  # the strategies do reach the parser's refusals


@pytest.mark.parametrize("name", sorted(fuzz_inputs.targets()))
def test_the_seeds_are_what_the_parser_accepts(name, tmp_path):
    """Mutations start from real inputs (the famous bad ones aside), so they explore near the accepted."""
    target = fuzz_inputs.targets()[name]
    outcomes = [target.check(data, tmp_path) for data in fuzz_inputs.seeds(name)]
    assert "crashed" not in outcomes and outcomes[0] == "accepted", target.crashes


def test_a_crash_is_counted_as_one():
    """The harness itself: an exception other than the refusal is a crash, with its traceback kept."""
    target = fuzz_inputs.Target("t", "test input", ValueError, lambda data, scratch: {}[data])
    assert target.check(b"x", None) == "crashed" and "KeyError" in target.crashes[0]
    refusing = fuzz_inputs.Target("r", "test input", ValueError, lambda data, scratch: int(data))
    assert refusing.check(b"x", None) == "refused" and refusing.check(b"7", None) == "accepted"
