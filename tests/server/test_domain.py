"""Properties of the pure rules (no database): commands and liveness."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from pike_server import domain

commands = st.lists(st.sampled_from(["pause", "resume", "halt"]), max_size=30)


@given(commands)
def test_command_version_grows_only_on_a_change_and_repeats_change_nothing(seq: list) -> None:
    state, version = "running", 0
    for cmd in seq:
        out = domain.apply_command(state, version, cmd)
        assert out.state == domain.COMMAND_STATE[cmd]
        assert out.changed == (state != out.state)
        assert out.version == version + int(out.changed)
        again = domain.apply_command(out.state, out.version, cmd)
        assert not again.changed and again.version == out.version
        state, version = out.state, out.version


@given(st.floats(0, 1e9), st.floats(0, 1e4), st.floats(0.1, 1e4))
def test_lost_exactly_when_silent_past_the_timeout(seen: float, silence: float,
                                                   timeout: float) -> None:
    now = seen + silence
    lost = domain.is_lost(seen, now, timeout)
    assert lost == (now - seen > timeout)
    shown = domain.shown_state("paused", seen, now, timeout)
    assert shown == ("lost" if lost else "paused")
    assert domain.shown_state("halted", seen, now, timeout) == "halted"


def test_tokens_are_unique_and_only_their_hash_is_kept() -> None:
    tokens = {domain.new_token() for _ in range(100)}
    assert len(tokens) == 100
    t = tokens.pop()
    assert t.startswith(domain.TOKEN_PREFIX) and len(domain.hash_token(t)) == 64
    assert domain.hash_token(t) != t
