import pytest

from jumpstart_zoo.errors import InvalidPolicyId
from jumpstart_zoo.ids import ALGORITHMS, PolicyId, parse_policy_id


def test_parse_valid_ids():
    pid = parse_policy_id("iql/antmaze-large-play/trial-42")
    assert pid == PolicyId("iql", "antmaze-large-play", "trial-42")
    assert pid.kind == "trial" and pid.number == 42 and str(pid) == "iql/antmaze-large-play/trial-42"
    seed = parse_policy_id("cql/hopper-expert/seed-3@v1.0")
    assert seed.kind == "seed" and seed.number == 3 and seed.revision == "v1.0"
    assert seed.base == "cql/hopper-expert/seed-3"
    assert parse_policy_id("bc/atari-pong/best").kind == "alias"
    assert parse_policy_id("dt/demo-cartpole-scripted/p95").number is None
    assert set(ALGORITHMS) == {"bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac", "act", "vqbet",
                               "diffusion"}


@pytest.mark.parametrize("bad, part, suggestion", [
    ("iql/antmaze-larg-play/trial-42", "dataset", "antmaze-large-play"),
    ("iqll/hopper-expert/seed-1", "algorithm", "iql"),
    ("rebrak/hopper-expert/seed-1", "algorithm", "rebrac"),
    ("iql/hopper-expert/trail-3", "selector", None),
    ("iql/hopper-expert/bestt", "selector", "best"),
    ("iql/hopper-expert/seed-01", "selector", None),
    ("iql/hopper-expert", "id", None),
    ("iql//trial-1", "id", None),
    ("iql/hopper-expert/trial-1/x", "id", None),
    ("IQL/hopper-expert/trial-1", "id", None),
    ("iql/hopper-expert/trial-1@", "revision", None),
    ("iql/D4RL/antmaze/large-play-v1/trial-1", "id", None),
])
def test_bad_ids_name_the_part(bad, part, suggestion):
    with pytest.raises(InvalidPolicyId) as ei:
        parse_policy_id(bad)
    assert ei.value.part == part
    assert isinstance(ei.value, ValueError)
    assert bad in str(ei.value)
    if suggestion:
        assert suggestion in ei.value.choices
        assert f"'{suggestion}'" in str(ei.value)


def test_dataset_error_message_is_the_one_users_see():
    with pytest.raises(InvalidPolicyId, match=r"unknown dataset 'antmaze-larg-play'; did you mean "
                                              r"'antmaze-large-play'"):
        parse_policy_id("iql/antmaze-larg-play/trial-42")


def test_non_string_id():
    with pytest.raises(InvalidPolicyId):
        parse_policy_id(42)  # type: ignore[arg-type]


def test_a_submission_selector_parses_and_is_not_an_alias():
    from jumpstart_zoo.ids import parse_policy_id

    pid = parse_policy_id("iql/hopper-expert/sub-12")
    assert pid.kind == "sub" and pid.number == 12
    for bad in ("iql/hopper-expert/sub-", "iql/hopper-expert/sub-01", "iql/hopper-expert/sub-x"):
        with pytest.raises(InvalidPolicyId, match="sub-<n>"):
            parse_policy_id(bad)
