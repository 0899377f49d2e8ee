"""`dsplotter run`: a SIGTERM during start-up is a clean stop (exit 0), even when the code it
interrupts wraps the handler's exception in its own (pydantic-core builds a schema in a
`SchemaError`, an import in an `ImportError`)."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from service import run_cli


@pytest.fixture
def restored_handlers() -> Iterator[None]:
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _wrapping(exc_type: type[Exception]):
    def validate(path: str) -> object:
        try:
            signal.raise_signal(signal.SIGTERM)  # the handler runs here, inside "their" code
        except Exception as e:
            raise exc_type(f"wrapped: {e!r}") from e
        raise AssertionError("the start-up handler did not raise")
    return validate


@pytest.mark.parametrize("exc_type", [RuntimeError, ValueError, ImportError])
def test_a_wrapped_early_sigterm_exits_0(exc_type: type[Exception], restored_handlers: None,
                                         monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(run_cli, "validate", _wrapping(exc_type))
    assert run_cli._run([]) == 0
    assert "terminated while starting" in capsys.readouterr().err


def test_a_wrapped_sigterm_inside_the_daemon_exits_0(restored_handlers: None,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    import service.daemon

    def run_daemon(*args: object, **kwargs: object) -> int:
        return _wrapping(RuntimeError)("")  # type: ignore[return-value]

    monkeypatch.setattr(service.daemon, "run_daemon", run_daemon)
    assert run_cli._run(["--state-dir", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "terminated while starting" in out.err
    assert '"event": "failed"' not in out.out


def test_a_failure_without_a_signal_is_still_a_failure(restored_handlers: None,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    def validate(path: str) -> object:
        raise RuntimeError("a real start-up bug")

    monkeypatch.setattr(run_cli, "validate", validate)
    with pytest.raises(RuntimeError, match="a real start-up bug"):
        run_cli._run([])
