"""The ``deploy`` command: run an emitted controller artifact.

    deploy ARTIFACT_DIR [--plant sim|udp] [--duration S] [--lockstep | --realtime]
                        [--log FILE.mcap] [--seed N] [--json]
    deploy emulate --port P --peer-port Q (--key-file F | --key-env V) [...]
    deploy inspect FILE.mcap --out DIR [--json]
    deploy bench [--duration S] [--json]

Default: the in-process simulated plant (numpy), paced in real time, with a one-line live
status on a terminal. ``--lockstep`` runs as fast as possible and deterministically
(simulated plant only). ``--plant udp`` talks to a valve/sensor bridge (or to
``deploy emulate``) with the protocol of docs/protocol.md.
Exit codes: 0 done (see the summary for balance and trips), 2 bad input (unreadable or
invalid artifact, unknown plant kind, unreadable key, port in use), 1 internal error.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from pathlib import Path

from runtime.cliutil import add_json_flag, console_main, print_json, run_main
from runtime.errors import ConfigError
from runtime.units import BAR, P_ATM

PLANTS = ("sim", "udp")
SUBCOMMANDS = ("emulate", "inspect", "bench")


def build_parser() -> argparse.ArgumentParser:
    from runtime.cliutil import seed

    p = argparse.ArgumentParser(
        prog="deploy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="A run exits 0 when it completed its duration (the summary says whether it "
        "balanced) and 4 when it ended in a safe state instead: a supervisor trip (sensor "
        "timeout or device lost, a device that stopped following, a limit), or a refusal "
        "to arm; one line on stderr says why, and the summary's end_reason names it.",
    )
    p.add_argument(
        "artifact", type=Path, help="controller artifact directory (controller.json + .npz)"
    )
    p.add_argument("--plant", default="sim", help=f"plant interface: {', '.join(PLANTS)}")
    p.add_argument("--duration", type=float, default=10.0, help="run time [s]")
    pacing = p.add_mutually_exclusive_group()
    pacing.add_argument(
        "--lockstep", action="store_true", help="as fast as possible, deterministic (sim)"
    )
    pacing.add_argument("--realtime", action="store_true", help="paced at 200 Hz (the default)")
    p.add_argument("--log", type=Path, default=None, help="write an MCAP telemetry log (Foxglove)")
    p.add_argument(
        "--seed", type=seed, default=0, help="sensor-noise seed of the simulated plant (>= 0)"
    )
    p.add_argument(
        "--substeps",
        type=int,
        default=None,
        help="simulated plant: RK4 sub-steps per tick (default: the artifact's evaluation "
        "in lockstep, 2 in real time: the numpy plant costs ~1.4 ms per sub-step)",
    )
    p.add_argument("--beta0", type=float, default=5.0, help="simulated plant: initial beta [deg]")
    udp = p.add_argument_group("udp plant")
    udp.add_argument(
        "--port",
        type=int,
        default=None,
        help="local UDP port, where the device sends its sensor frames (required with "
        "--plant udp; 0 picks a free one; the bound address is printed on stderr)",
    )
    udp.add_argument("--peer-port", type=int, default=None, help="the bridge's UDP port")
    udp.add_argument("--peer-host", default="127.0.0.1", help="the bridge's address")
    udp.add_argument("--bind", default="127.0.0.1", help="local address (loopback unless told)")
    key = udp.add_mutually_exclusive_group()
    key.add_argument("--key-file", help="file holding the hex HMAC key (mode 0600)")
    key.add_argument("--key-env", help="environment variable holding the hex HMAC key")
    add_json_flag(p)
    p.set_defaults(func=run)
    return p


def _status_line(k: int, rec: dict) -> None:
    if k % 20 == 0:
        sys.stderr.write(
            f"\rt={rec['t']:6.2f}s  alpha={math.degrees(rec['alpha']):+7.2f}deg  "
            f"beta={math.degrees(rec['beta']):+7.2f}deg  pA={(rec['p_a'] - P_ATM) / BAR:5.2f}bar  "
            f"pB={(rec['p_b'] - P_ATM) / BAR:5.2f}bar  late={rec['late_ticks']}  {rec['mode']:8s}"
        )
        sys.stderr.flush()


def _artifact_plant(controller):
    """The plant the artifact was evaluated on (its SI values are stored in the artifact),
    checked against the stored digest; the reference plant for artifacts without one."""
    from runtime.errors import ArtifactError
    from runtime.physics.params import reference_params

    values = controller.meta.get("plant")
    if values is None:
        return reference_params()
    try:
        plant = reference_params().replace(**{k: float(v) for k, v in values.items()})
    except (ConfigError, TypeError, ValueError) as exc:
        raise ArtifactError("meta.plant", f"not a plant parameter set: {exc}") from None
    if plant.digest() != controller.meta.get("plant_digest"):
        raise ArtifactError("meta.plant", "does not match meta.plant_digest")
    return plant


def _plant(args, controller, n_ticks: int, realtime: bool):
    """Build the plant interface named by ``--plant`` (validated before anything starts)."""
    from runtime.loop import SimPlant, UdpPlant, noise_rows
    from runtime.physics.plant import StepConfig

    if args.plant == "sim":
        evaluation = controller.meta.get("evaluation", {})
        substeps = args.substeps
        if substeps is None:
            substeps = 2 if realtime else int(evaluation.get("substeps", 20))
        elif not 1 <= substeps <= 1000:
            raise ConfigError("--substeps", f"{substeps} is not in [1, 1000]; give 1 to 1000")
        step = StepConfig.covering(substeps, pwm=evaluation.get("pwm", "averaged"))
        plant = _artifact_plant(controller)
        return SimPlant(
            plant, step, noise_rows(args.seed, n_ticks), beta0=math.radians(args.beta0)
        ), plant.gas.p0
    from runtime.io.protocol import load_key
    from runtime.io.udp import UdpBridge

    if args.port is None:
        raise ConfigError(
            "--port", "the udp plant needs the local port the device sends to (0: any free port)"
        )
    if not 0 <= args.port <= 65535:
        raise ConfigError("--port", f"{args.port} is not a UDP port; give 0 to 65535")
    if args.peer_port is None:
        raise ConfigError("--peer-port", "the udp plant needs the bridge's port")
    if not 1 <= args.peer_port <= 65535:
        raise ConfigError("--peer-port", f"{args.peer_port} is not a UDP port; give 1 to 65535")
    if not (args.key_file or args.key_env):
        raise ConfigError("--key-file", "the udp plant needs a key (--key-file or --key-env)")
    key = load_key(key_file=args.key_file, key_env=args.key_env)
    p0 = _artifact_plant(controller).gas.p0
    bridge = UdpBridge(
        key=key, peer_port=args.peer_port, port=args.port, host=args.bind, peer_host=args.peer_host
    )
    print(f"deploy: bridge {bridge.local_address} -> {bridge.peer_address}", file=sys.stderr)
    sys.stderr.flush()
    return UdpPlant(bridge), p0


def run(args) -> int:
    from runtime import artifact
    from runtime.cliutil import EXIT_SAFE_STOP
    from runtime.loop import END_COMPLETED, realtime_priority
    from runtime.loop import run as run_loop

    if args.plant not in PLANTS:
        raise ConfigError("--plant", f"{args.plant!r} is not one of {PLANTS}")
    if not (math.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise ConfigError("--duration", f"{args.duration!r} s is not in (0, 3600]")
    if not (math.isfinite(args.beta0) and abs(args.beta0) < 90.0):
        raise ConfigError("--beta0", f"{args.beta0!r} deg is not in (-90, 90)")
    realtime = not args.lockstep
    if args.plant == "udp" and not realtime:
        raise ConfigError("--lockstep", "only the simulated plant can run in lockstep")
    controller = artifact.load(args.artifact)
    n_ticks = int(round(args.duration * controller.inner_hz))
    if n_ticks < 1:
        raise ConfigError(
            "--duration",
            f"{args.duration!r} s is shorter than one tick ({1 / controller.inner_hz} s)",
        )
    plant, p0 = _plant(args, controller, n_ticks, realtime)
    telemetry, entered = None, False
    live = _status_line if (realtime and sys.stderr.isatty() and not args.json) else None
    try:
        telemetry = open_log(args.log, controller, args.artifact) if args.log else None
        with realtime_priority() if realtime else contextlib.nullcontext(None) as spin:
            entered = True  # from here the loop runs the plant's shutdown on every way out
            _, summary = run_loop(
                controller,
                plant,
                n_ticks=n_ticks,
                realtime=realtime,
                p0=p0,
                telemetry=telemetry,
                on_tick=live,
                spin=spin or 0.0,
            )
    finally:
        if live:
            sys.stderr.write("\n")
        if telemetry is not None:
            stats = telemetry.close()
        if hasattr(plant, "bridge"):
            plant.bridge.close() if entered else _vent_and_close(plant)
    summary.update({"controller": controller.name, "plant": args.plant, "realtime": realtime})
    if telemetry is not None:
        summary["log"] = {"path": str(args.log), "written": stats.written, "dropped": stats.dropped}
    if args.json:
        print_json(summary)
    else:
        print(_summary_text(controller.name, summary))
    if summary["end_reason"] != END_COMPLETED:
        print(f"deploy: safe stop: {_end_line(summary)}", file=sys.stderr)
        return EXIT_SAFE_STOP
    return 0


def _summary_text(name: str, summary: dict) -> str:
    text = (
        f"{name}: end={summary['end_reason']} balanced={summary['balanced']} "
        f"alpha p2p={summary['alpha_p2p_deg']} deg beta rms={summary['beta_rms_deg']} deg "
        f"ticks={summary['ticks']}/{summary['ticks_planned']} "
        f"fresh={summary['fresh_samples']} late={summary['late_ticks']} trips={summary['trips']}"
    )
    link = summary.get("link")
    if link is not None:
        rejected = {k: v for k, v in link["rejected"].items() if v}
        checks = {k: v for k, v in link["host_checks"].items() if v}
        text += (
            f"\n  link: sent={link['sent']} accepted={link['accepted']} "
            f"rejected={rejected or 0} host_checks={checks or 0}"
        )
    return text


def _end_line(summary: dict) -> str:
    """One line: why the run ended in a safe state and what the shutdown did."""
    line = f"{summary['end_reason']}: {summary['end_detail']}"
    trip = summary.get("trip")
    if trip is not None and trip["t_s"] is not None:
        line += f" (t = {trip['t_s']:.3f} s)"
    shutdown = summary.get("shutdown") or {}
    if shutdown.get("device_lost"):
        line += "; device lost: no frames while venting, its watchdog vents"
    elif shutdown.get("vented"):
        closed = "closed" if shutdown.get("closed_acknowledged") else "CLOSED not acknowledged"
        line += f"; device vented, {closed}"
    elif "vented" in shutdown:
        line += "; vent not confirmed by the device"
    return line


def open_log(path: Path, controller, artifact_dir: Path):
    """The telemetry writer; its metadata name the controller and the SHA-256 of the
    artifact's controller.json (``synthesize calibrate --log`` checks it)."""
    from runtime.control.nmpc import sha256_file
    from runtime.telemetry import DEFAULT_TICK_FIELDS, TelemetryWriter

    fields = dict(DEFAULT_TICK_FIELDS, x_hat=f"number[{controller.law.A_d.shape[0]}]")
    metadata = {
        "controller": controller.name,
        "artifact_sha256": sha256_file(artifact_dir / "controller.json"),
    }
    return TelemetryWriter(path, tick_fields=fields, metadata=metadata)


def _vent_and_close(plant) -> None:
    """Last resort when a run never reached the loop's own shutdown: one VENT (zero duties,
    as the protocol requires without ARM), then close the socket."""
    from runtime.io.protocol import CommandFlags

    try:
        plant.bridge.send_command((0.0, 0.0, 0.0, 0.0), CommandFlags.VENT)
    finally:
        plant.bridge.close()


def _inspect(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="deploy inspect",
        description="Summarise an MCAP telemetry log and export OUT/ticks.parquet, "
        "OUT/events.parquet and OUT/telemetry.png. OUT is created, or replaced if an earlier "
        "workbench command wrote it; a directory holding other files, or the log itself, is "
        "refused (exit 2). A truncated log (a crash) is read up to its last complete record "
        "(exit 0); a corrupted one up to the damage, which the summary names (exit 5).",
    )
    p.add_argument("log", type=Path, help="MCAP file written by deploy --log")
    p.add_argument("--out", type=Path, required=True, help="output directory (see above)")
    add_json_flag(p)

    def func(args) -> int:
        from runtime.cliutil import EXIT_PARTIAL, output_stage
        from runtime.telemetry import inspect, summary_text

        if not args.log.is_file():
            raise ConfigError(str(args.log), "log file not found")
        with output_stage(args) as stage:
            summary = inspect(args.log, stage)
        summary["files"] = {k: str(args.out / v) for k, v in summary["files"].items()}
        if args.json:
            print_json(summary)
        else:
            print(summary_text(args.log, summary))
        damage = summary["damage"]
        if damage is not None and damage != "truncated":
            print(f"warning: {args.log}: {damage}; records after it not read", file=sys.stderr)
            return EXIT_PARTIAL
        return 0

    p.set_defaults(func=func)
    return run_main(p, argv)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "emulate":
        from runtime.io.emulator import main as emulate

        return emulate(argv[1:])
    if argv and argv[0] == "inspect":
        return _inspect(argv[1:])
    if argv and argv[0] == "bench":
        from runtime.bench import main as bench

        return bench(argv[1:])
    return run_main(build_parser(), argv)


def console() -> None:
    """The ``deploy`` console script: :func:`main`, then the process exit."""
    console_main(main)


if __name__ == "__main__":
    console()
