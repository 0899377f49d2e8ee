"""`dsplotter run --config FILE` (the daemon) and `dsplotter check-config FILE` (validate only)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import traceback
from collections.abc import Sequence

from service import exit_codes
from service.config import (
    ConfigFileError,
    DaemonConfig,
    config_warnings,
    default_config_path,
    load_config,
)


def validate(path: str) -> tuple[DaemonConfig, list[str]]:
    """The one validation both `check-config` and `run` use: the config file, the token it names
    and the orientation file it names. Returns (config, warnings); raises `ConfigFileError`
    listing every problem (one line each, keyed as written, secrets not shown)."""
    cfg = load_config(path)
    problems: list[str] = []
    try:
        cfg.api.resolve_token()
    except ConfigFileError as e:
        problems += e.problems
    if cfg.orientation.initial_file is not None:
        from service.daemon import load_orientation_file

        try:
            load_orientation_file(cfg.orientation.initial_file)
        except ConfigFileError as e:
            problems += e.problems
    if problems:
        raise ConfigFileError(path, problems)
    return cfg, config_warnings(cfg)


def _failed(error: str) -> None:
    """The last line of every failed start: one JSON object on stdout."""
    print(json.dumps({"event": "failed", "error": error}), flush=True)


def format_maps(cfg: DaemonConfig) -> list[str]:
    """The effective register map of every device: address, type, word order, scale per field."""
    out = []
    devs = cfg.devices
    every = [(f"devices.{k}", v) for k in ("encoders", "left_stage", "right_stage")
             if (v := getattr(devs, k)) is not None]
    every += [(f"devices.counters.{k}", v) for k, v in devs.counters.items()]
    every += [(f"devices.stages.{k}", v) for k, v in devs.stages.items()]
    for key, dev in every:
        out.append(f"{key} ({dev.profile}, bus {dev.bus!r}, id {dev.device_id}):")
        rmap = dev.register_map()
        for name, f in sorted(rmap.fields.items(), key=lambda t: (t[1].kind, t[1].address)):
            extra = "" if f.offset == 0 else f" offset {f.offset:g}"
            extra += "" if f.sign == 1 else " sign -1"
            out.append(f"  {name:<12} {f.kind:<7} {f.address:>5}  {f.dtype:<7} "
                       f"{f.word_order:<6} scale {f.scale:g}{extra}  ({f.access})")
    return out


def _check_config(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="dsplotter check-config",
                                     description="Validate a daemon config; starts nothing.")
    parser.add_argument("config", nargs="?", help="TOML file (default: the embedded default)")
    parser.add_argument("--config", dest="config_opt", help="TOML file (same as the positional)")
    parser.add_argument("--show-maps", action="store_true",
                        help="print the effective register map of every device")
    args = parser.parse_args(list(argv))
    path = args.config_opt or args.config or str(default_config_path())
    try:
        cfg, warnings = validate(path)
    except ConfigFileError as e:
        print(str(e), file=sys.stderr)
        return exit_codes.CONFIG
    for w in warnings:
        print(f"{path}: warning: {w}", file=sys.stderr)
    buses = ", ".join(f"{n} ({b.kind})" for n, b in cfg.buses.items())
    sync = ""  # what loop.broadcast_latch / devices.*.feed_forward ("auto") resolve to
    if cfg.latch_on:
        sync = f"broadcast latch on {cfg.latch_bus}; "
    ff = [n for n in cfg.devices.all_stages() if cfg.feed_forward_on(n)]
    if ff:
        sync += f"feed-forward: {', '.join(ff)}; "
    print(f"{path}: OK; buses: {buses}; loop period {cfg.period_s * 1000:.2f} ms; {sync}"
          f"API on {cfg.api.host}:{cfg.api.port}")
    if args.show_maps:
        print("\n".join(format_maps(cfg)))
    return exit_codes.OK


class _TerminatedEarly(Exception):
    """SIGTERM / SIGINT arrived before the daemon installed its own handlers."""


def _run(argv: Sequence[str]) -> int:
    # Until the daemon's event loop takes over the signals, a SIGTERM ends start-up cleanly.
    # The handler raises into whatever runs at that instant (an import, pydantic building a
    # schema), and that code may wrap the exception in its own: so the signal is also recorded,
    # and any failure after it counts as the termination it is.
    signalled: list[int] = []

    def terminate_early(signum: int, frame: object) -> None:
        signalled.append(signum)
        raise _TerminatedEarly()

    signal.signal(signal.SIGTERM, terminate_early)
    signal.signal(signal.SIGINT, terminate_early)
    try:
        return _run_daemon(argv, signalled)
    except Exception as e:
        if not (isinstance(e, _TerminatedEarly) or signalled):
            raise
        print("dsplotter run: terminated while starting", file=sys.stderr)
        return 0


def _run_daemon(argv: Sequence[str], signalled: list[int]) -> int:
    parser = argparse.ArgumentParser(prog="dsplotter run", description="Run the control daemon.")
    parser.add_argument("--config", help="TOML file (default: the embedded default)")
    parser.add_argument("--state-dir", help="override state_dir (SQLite store)")
    parser.add_argument("--api-port", type=int, help="override api.port (0 = any free port)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(list(argv))
    path = args.config or str(default_config_path())
    try:
        cfg, warnings = validate(path)
    except ConfigFileError as e:
        if signalled:
            raise _TerminatedEarly() from e
        print(str(e), file=sys.stderr)
        _failed(f"invalid config {path}: " + "; ".join(e.problems))
        return exit_codes.CONFIG
    for w in warnings:
        print(f"{path}: warning: {w}", file=sys.stderr)
    from service.daemon import run_daemon  # heavy imports only when running

    try:
        return run_daemon(cfg, state_dir=args.state_dir, api_port=args.api_port,
                          log_level=args.log_level)
    except _TerminatedEarly:
        raise
    except Exception as e:  # every start-up failure ends with the failed line
        if signalled:  # the early handler's exception, wrapped by the code it interrupted
            raise _TerminatedEarly() from e
        traceback.print_exc(file=sys.stderr)
        _failed(f"{type(e).__name__}: {e}")
        return exit_codes.FAILED


def main(name: str, argv: Sequence[str]) -> int:
    """Entry point for the dispatcher: `name` is "run" or "check-config"."""
    if name == "check-config":
        return _check_config(argv)
    return _run(argv)
