"""``khepera-lab export`` (a policy as C99 or ONNX) and ``khepera-lab bridge`` (a world the robot program
in ``deploy/khepera4`` drives over a local socket: software in the loop)."""

from __future__ import annotations

import argparse
from pathlib import Path

from khepera_lab.cli.options import DURATION, CliError
from khepera_lab.model.validation import cli_float, cli_int, cli_path


def add_deploy_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``export`` and ``bridge``."""
    parser = sub.add_parser(
        "export",
        help="write a policy as C99 (policy.h, policy.c) or ONNX (policy.onnx) for a real robot",
        description="Export a trained policy for a real Khepera IV: --format c writes policy.h and policy.c "
        "(the weights as static const float arrays, khepera_policy_forward(obs, wheels), no allocation, no "
        "libm beyond tanhf, and khepera_policy_observe, which builds the observation from the IR raw "
        "readings as the lab does); --format onnx writes policy.onnx (input 'observation', output "
        "'wheel_speeds' in m/s). Both take the observation the numpy actor takes and return (v_L, v_R) in "
        "m/s: clipping, scaling, tanh and the wheel limit are inside. Nothing is written outside --out.",
    )
    parser.add_argument(
        "policy",
        metavar="POLICY",
        help="a shipped policy (follower, leader), a folder 'train' wrote, or a .safetensors file",
    )
    parser.add_argument("--format", choices=["c", "onnx"], required=True, help="c (C99) or onnx")
    parser.add_argument("--out", type=cli_path("--out"), required=True, help="the folder to write into")
    parser.set_defaults(handler=_export)

    bridge = sub.add_parser(
        "bridge",
        help="run a scenario's world for robot programs that connect over a local socket (software in the loop)",
        description="Run a scenario whose robots are driven by external programs: the robot program in "
        "deploy/khepera4 built with its simulator bridge (make sim). Each program connects to HOST:PORT, "
        "names its robot, and then, every control period, gets that robot's encoder counts and IR raw "
        "readings and answers with its wheel speeds; the world steps once every program has answered. "
        "Avoidance and the shield are the programs' own (the world runs without them). Writes the run "
        "like 'run' does.",
    )
    bridge.add_argument("scenario", metavar="SCENARIO_OR_FILE", help="a built-in scenario or a scenario file")
    bridge.add_argument(
        "--port", type=cli_int("--port", 0, 65535), default=7650, help="TCP port (default 7650; 0: any)"
    )
    bridge.add_argument(
        "--host", default="127.0.0.1", choices=["127.0.0.1", "localhost"], help="listen on loopback only"
    )
    bridge.add_argument("--duration", type=DURATION, help="simulated seconds (default: the scenario's)")
    group = bridge.add_mutually_exclusive_group()
    group.add_argument("--cooperative", dest="cooperative", action="store_true", default=None)
    group.add_argument("--no-cooperative", dest="cooperative", action="store_false")
    bridge.add_argument(
        "--wait",
        type=cli_float("--wait", 0.0, 600.0, low_open=True),
        default=30.0,
        help="seconds to wait for every program to connect, and for each answer (default 30)",
    )
    bridge.add_argument(
        "--firmware-speeds",
        action="store_true",
        help="round the programs' wheel speeds to the firmware unit (0.678181 mm/s), as kh4_set_speed does",
    )
    bridge.add_argument("--out", type=cli_path("--out"), default=Path("runs/bridge"), help="output folder")
    bridge.set_defaults(handler=_bridge)


def _export(args: argparse.Namespace) -> int:
    from khepera_lab.deploy.policy import load_exportable, output_folder

    policy = load_exportable(args.policy)
    folder = output_folder(args.out)
    if args.format == "c":
        from khepera_lab.deploy.c_source import write_c

        written = write_c(policy, folder)
    else:
        from khepera_lab.deploy.onnx_model import write_onnx

        written = write_onnx(policy, folder)
    names = ", ".join(path.name for path in written)
    print(f"wrote {names} to {folder} (inputs: {', '.join(policy.spec.observation_names)})")
    return 0


def _bridge(args: argparse.Namespace) -> int:
    from khepera_lab.deploy.bridge import BridgeError, SimulatorBridge, bridge_scenario
    from khepera_lab.experiments.metrics import compute_metrics, format_metrics
    from khepera_lab.experiments.recorder import TrajectoryWriter
    from khepera_lab.model.scenario import load_scenario, save_scenario

    scenario = bridge_scenario(load_scenario(args.scenario), duration=args.duration, cooperative=args.cooperative)
    bridge = SimulatorBridge(
        scenario, host=args.host, port=args.port, wait=args.wait, firmware_speeds=args.firmware_speeds
    )
    print(f"bridge: {scenario.name} on {args.host}:{bridge.port}, waiting for {', '.join(bridge.names)}", flush=True)
    try:
        frames = bridge.run()
    except BridgeError as error:
        raise CliError(str(error)) from None
    finally:
        bridge.close()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    with TrajectoryWriter(out / "trajectory.csv", out / "trajectory.parquet") as writer:
        for frame in frames:
            writer.write(frame)
    metrics = compute_metrics(frames)
    metrics.write_json(out / "metrics.json")
    save_scenario(scenario, out / "scenario.yaml")
    print(format_metrics(metrics))
    print(f"bridge: {len(frames)} steps; wrote {out}/trajectory.csv, trajectory.parquet, metrics.json, scenario.yaml")
    return 0
