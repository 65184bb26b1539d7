"""Key expressions of protocol v1."""

from __future__ import annotations

import pytest
from gendp_protocols import DEFAULT_PREFIX, Keys


def test_default_keys_match_the_protocol() -> None:
    k = Keys()
    assert DEFAULT_PREFIX == "gendp"
    assert k.obs("aloha-1") == "gendp/robots/aloha-1/obs"
    assert k.actions("aloha-1") == "gendp/robots/aloha-1/actions"
    assert k.errors("aloha-1") == "gendp/robots/aloha-1/errors"
    assert k.infer("aloha-1") == "gendp/robots/aloha-1/infer"
    assert k.fields("aloha-1") == "gendp/robots/aloha-1/fields"
    assert k.server_info("gpu-0") == "gendp/servers/gpu-0/info"
    assert k.alive_server("gpu-0") == "gendp/alive/servers/gpu-0"
    assert k.alive_robot("aloha-1") == "gendp/alive/robots/aloha-1"


def test_wildcards_and_prefix() -> None:
    k = Keys(prefix="lab/bench2")
    assert k.obs("r") == "lab/bench2/robots/r/obs"
    assert k.all_obs() == "lab/bench2/robots/*/obs"
    assert k.all_infer() == "lab/bench2/robots/*/infer"
    assert k.all_server_info() == "lab/bench2/servers/*/info"
    assert k.all_alive_servers() == "lab/bench2/alive/servers/*"
    assert k.all_alive_robots() == "lab/bench2/alive/robots/*"


@pytest.mark.parametrize("leaf", ["obs", "actions", "errors", "infer", "fields"])
def test_ids_are_recovered_from_keys(leaf: str) -> None:
    k = Keys(prefix="a/b")
    key = getattr(k, leaf)("robot_7")
    assert k.robot_id_of(key) == "robot_7"
    assert k.server_id_of(k.alive_server("s1")) == "s1"
    assert k.server_id_of(k.server_info("s2")) == "s2"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "r$", "q?", "x#"])
def test_bad_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="robot id"):
        Keys().obs(bad)
    with pytest.raises(ValueError, match="server id"):
        Keys().server_info(bad)


@pytest.mark.parametrize("prefix", ["", "/gendp", "gendp/"])
def test_bad_prefix_is_refused(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix=prefix)


def test_foreign_keys_are_refused() -> None:
    with pytest.raises(ValueError):
        Keys().robot_id_of("other/robots/r/obs")
    with pytest.raises(ValueError):
        Keys().server_id_of("gendp/robots/r/obs")


def test_robot_ids_are_recovered_from_liveliness_keys() -> None:
    k = Keys(prefix="a/b")
    assert k.alive_robot_id_of(k.alive_robot("robot_7")) == "robot_7"
    for foreign in ("a/b/alive/servers/s1", "gendp/alive/robots/r", "a/b/alive/robots/x/y"):
        with pytest.raises(ValueError):
            k.alive_robot_id_of(foreign)
