"""Every key comes from shared/topics.py: stream names resolve to their keys, full keys pass."""
from shared.topics import STREAMS, Topics


def test_stream_names_resolve_to_the_stack_keys_and_full_keys_pass_through():
    t = Topics("ns1", "bot")
    assert [t.key(n) for n in STREAMS] == [t.state, t.plan, t.setpoint, t.cmd_velocity, t.cmd_push, t.control]
    assert t.key("plan") == "ns1/bot/plan"
    assert t.key("faults/bot/plan") == "faults/bot/plan"
    assert t.key("diag/planner") == "diag/planner"          # not a stream name: taken as a full key
