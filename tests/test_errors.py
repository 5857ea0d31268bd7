"""One exception tree: every exception class defined in wmr_rt and hil derives from ``WmrRtError``, and still from
the builtin it derived from before (so that existing ``except ValueError`` callers catch it)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

import hil
import wmr_rt
from wmr_rt.config.loader import ConfigError, read_toml
from wmr_rt.errors import WmrRtError

#: The session's control-flow signals: BaseException, as KeyboardInterrupt is, so that they unwind past
#: ``except Exception``; they are no errors and stay out of the tree.
CONTROL_FLOW = {"wmr_rt.session._Signalled", "wmr_rt.session._OutputLost"}


def _defined_exceptions() -> dict[str, type[BaseException]]:
    found: dict[str, type[BaseException]] = {}
    for package in (wmr_rt, hil):
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            if info.name.endswith("__main__"):
                continue  # running it is what importing it does
            module = importlib.import_module(info.name)
            for _, obj in inspect.getmembers(module, inspect.isclass):
                if issubclass(obj, BaseException) and obj.__module__ == info.name:
                    found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_exception_class_derives_from_wmr_rt_error() -> None:
    found = _defined_exceptions()
    # The walk reached the modules: the classes named in the issue are among what it found.
    for name in (
        "wmr_rt.config.loader.ConfigError",
        "wmr_rt.flightlog.reader.reader.LogError",
        "wmr_rt.session.SessionError",
    ):
        assert name in found
    outside = sorted(name for name, cls in found.items() if not issubclass(cls, WmrRtError))
    assert outside == sorted(CONTROL_FLOW)
    for name in CONTROL_FLOW:
        assert not issubclass(found[name], Exception)  # BaseException only: not caught by ``except Exception``


@pytest.mark.parametrize(
    ("module", "name", "builtin"),
    [
        ("wmr_rt.config.loader", "ConfigError", ValueError),
        ("wmr_rt.flightlog.reader.reader", "LogError", ValueError),
        ("wmr_rt.cli.outputs", "OutputError", ValueError),
        ("wmr_rt.path.live_reference", "KeyFileError", ValueError),
        ("wmr_rt.session", "SessionError", RuntimeError),
        ("wmr_rt.drive.bringup", "BringupError", RuntimeError),
        ("wmr_rt.flightlog.recorder", "RecorderError", RuntimeError),
        ("wmr_rt.flightlog.writer.live", "LiveError", RuntimeError),
        ("wmr_rt.doctor.common", "IpError", RuntimeError),
    ],
)
def test_each_keeps_its_builtin(module: str, name: str, builtin: type[Exception]) -> None:
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, WmrRtError)
    assert issubclass(cls, builtin)


def test_a_raised_config_error_is_caught_by_both(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\n")
    for catch in (WmrRtError, ValueError):
        with pytest.raises(catch) as info:
            read_toml(bad)
        assert isinstance(info.value, ConfigError)
        assert "bad.toml" in str(info.value)
