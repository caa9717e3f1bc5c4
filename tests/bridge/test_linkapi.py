"""Both transports meet the link contract (bridge.linkapi): every member of VehicleLinkApi, and
the methods of exactly the capabilities they declare."""
import inspect

import pytest

from bridge.link import VehicleLink
from bridge.linkapi import COMMANDS, MODES_BY_NAME, PARAMS, Commands, ModesByName, ParamAccess, VehicleLinkApi

CAPABILITIES = {PARAMS: ParamAccess, MODES_BY_NAME: ModesByName, COMMANDS: Commands}


def _methods(protocol) -> set[str]:
    return {name for name, member in vars(protocol).items()
            if not name.startswith("_") and (inspect.isfunction(member) or isinstance(member, property))}


def _transports():
    out = [VehicleLink]
    mavsdk_link = pytest.importorskip("bridge.mavsdk_link")
    return out + [mavsdk_link.MavsdkLink]


def test_the_protocols_name_what_the_callers_use():
    assert {"engage", "enter_offboard", "takeoff", "send_setpoint", "wait_until", "streaming"} <= _methods(VehicleLinkApi)
    assert _methods(ParamAccess) == {"get_param", "set_param"}
    assert _methods(ModesByName) == {"set_mode"}
    assert _methods(Commands) == {"command", "set_message_interval"}


@pytest.mark.parametrize("transport", _transports(), ids=lambda t: t.__name__)
def test_every_transport_has_the_whole_api_and_what_its_capabilities_promise(transport):
    missing = {m for m in _methods(VehicleLinkApi) if not hasattr(transport, m)}
    assert not missing, f"{transport.__name__} lacks {sorted(missing)}"
    assert not getattr(transport, "__abstractmethods__", None)
    assert transport.capabilities <= set(CAPABILITIES)
    for name, protocol in CAPABILITIES.items():
        has = {m for m in _methods(protocol) if hasattr(transport, m)}
        if name in transport.capabilities:
            assert has == _methods(protocol), f"{transport.__name__} declares {name} without {_methods(protocol) - has}"
        else:
            assert not has, f"{transport.__name__} has {sorted(has)} but does not declare {name}"


def test_the_capabilities_of_the_two_transports():
    _, mavsdk = _transports()
    assert VehicleLink.capabilities == {PARAMS, MODES_BY_NAME, COMMANDS}
    assert mavsdk.capabilities == {PARAMS}
