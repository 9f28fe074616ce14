"""Soak the whole system: random targets, random process kills and restarts, garbage on every key.

    python -m scripts.soak --minutes 30                 by hand (docs/reliability.md)
    python -m scripts.soak --minutes 2 --json out.json  what CI runs (tests/test_soak.py)
    python -m scripts.soak --minutes 5 --secure certs   the same over mutual TLS (fidex certs certs)

The deployment is scripts.fault_drills.Deployment (world, actuator, estimator, and `fidex move`
runs as the commander). Every --fault-every seconds one process, chosen at random, is SIGKILLed
and started again; every few seconds a burst of malformed payloads goes to the keys the services
read. At the end it prints one table: crashes (services that exited by themselves, tracebacks in
any log), states lost in transit within each estimator run, camera frames the estimator skipped,
how long the actuator took to hold after its commander or estimator went silent, how long each
restarted process took to publish and the others to use it, goals beyond the joint limits,
resident memory growth per service, and the image-to-state delay seen by a subscriber.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from fidex.service import protocol
from fidex.service.actuator.safety import SafetyLimits
from fidex.service.protocol import ImageHeader
from fidex.tools.demo.processes import ChildFailed
from scripts.fault_drills import ROLES, Deployment

WARM_UP_S = 20.0  # memory is compared from here on: imports and first allocations are done
FIRST_OUTPUT = {"world": "frame", "actuator": "encoders", "estimator": "state", "commander": "command"}
DEPENDENTS = {"world": ("state", "encoders"), "actuator": ("goal",), "estimator": ("goal",), "commander": ("goal",)}
GARBAGE = (b"", b"\xff\xfe", b"[" * 10_000 + b"]" * 10_000, b'{"schema": "fidex.command/1", "targets": NaN}',
           json.dumps({"schema": "fidex.command/1", "robot": "so100", "stamp": 1.0, "seq": 1, "frame": "calibrated",
                       "targets": {"elbow_flex": 99.0}}).encode(), b"x" * (2 << 20))


def soak(minutes: float, out: Path, fault_every_s: float, seed: int, secure: Path | None, say,
         resolution: str = "640x360") -> dict:
    rng = np.random.default_rng(seed)
    results = {"faults": [], "restart_failures": []}
    memory: dict[str, list[float]] = defaultdict(list)
    with Deployment(out, secure=secure, resolution=resolution) as deployment:
        started = time.monotonic()
        for role in ("world", "actuator", "estimator"):
            deployment.start(role)
        if deployment.wait_for("state", started, 180) is None:
            raise RuntimeError("the estimator never published a state")
        deployment.start("commander")
        say(f"up after {time.monotonic() - started:.1f} s; soaking {minutes:g} min")
        end = started + 60 * minutes
        next_fault, next_garbage, next_sample = time.monotonic() + fault_every_s, 0.0, 0.0
        crashed = []
        while time.monotonic() < end:
            try:
                deployment.check()
            except ChildFailed as err:
                crashed.append(str(err).splitlines()[0])
                break
            now = time.monotonic()
            if now >= next_sample:
                if now - started > WARM_UP_S:
                    for name, mb in deployment.rss_mb().items():
                        memory[f"{name} run {deployment.runs[name]}"].append(mb)
                next_sample = now + 5
            if now >= next_garbage:
                _garbage(deployment, rng)
                next_garbage = now + 3
            if now >= next_fault and end - now > 45:  # leave time to recover before the end
                role = str(rng.choice(ROLES))
                results["faults"].append(_fault(deployment, role, say))
                next_fault = time.monotonic() + fault_every_s
            time.sleep(0.2)
        results.update(_numbers(deployment, memory, crashed, minutes))
    return results


def _garbage(deployment: Deployment, rng: np.random.Generator) -> None:
    robot = deployment.robot.name
    keys = [protocol.command_key(robot), protocol.encoders_key(robot), protocol.offsets_key(robot),
            protocol.sim_goal_key(robot), protocol.camera_image_key(robot)]
    for _ in range(5):
        key = keys[rng.integers(len(keys))]
        # The bus takes goals as sent (the actuator owns the envelope): it gets only undecodable garbage here.
        choices = GARBAGE[:-2] + GARBAGE[-1:] if key == protocol.sim_goal_key(robot) else GARBAGE
        payload = choices[rng.integers(len(choices))]
        attachment = ImageHeader(robot, time.time(), 0, 640, 360).to_json() if key.endswith("image") else None
        deployment.session.put(key, payload, attachment=attachment)
    for key in (protocol.calibrate_key(robot), protocol.latest_state_key(robot), protocol.sim_truth_key(robot)):
        list(deployment.session.get(key, payload=GARBAGE[rng.integers(len(GARBAGE))], timeout=1.0))


def _fault(deployment: Deployment, role: str, say) -> dict:
    """Kill one role, measure the actuator's hold where it must hold, restart, measure the recovery."""
    killed = deployment.kill(role)
    fault = {"role": role}
    if role in ("commander", "estimator"):
        silent_since = (deployment.recorder["command"].last_before(killed) if role == "commander"
                        else deployment.wait_for("estimator gone", killed, 10))
        stale_after = (SafetyLimits.command_stale_after_s if role == "commander"
                       else SafetyLimits.estimate_stale_after_s)
        time.sleep(stale_after + 1.5)
        last_goal = deployment.recorder["goal"].last_before(time.monotonic())
        if silent_since is not None and last_goal is not None and last_goal > silent_since:
            fault["hold_after_deadline_ms"] = (last_goal - silent_since - stale_after) * 1e3
    else:
        time.sleep(2.0)
    restarted = deployment.start(role)
    first = deployment.wait_for(FIRST_OUTPUT[role], restarted, 180)
    if first is None:
        fault["recovered"] = False
        say(f"{role}: killed, restarted, no {FIRST_OUTPUT[role]} within 180 s")
        return fault
    fault["startup_s"] = first - restarted
    resumed = [deployment.wait_for(stream, first, 60) for stream in DEPENDENTS[role]]
    fault["recovered"] = all(r is not None for r in resumed)
    if fault["recovered"]:
        fault["others_resumed_s"] = max(r for r in resumed) - first
    say(f"{role}: killed and restarted; first {FIRST_OUTPUT[role]} after {fault['startup_s']:.1f} s, "
        + (f"the others using it {fault['others_resumed_s']:.2f} s later" if fault["recovered"] else "not recovered")
        + (f"; hold {fault['hold_after_deadline_ms']:.0f} ms after the watchdog's deadline"
           if "hold_after_deadline_ms" in fault else ""))
    return fault


# States go out with CongestionControl.DROP (the freshest state matters, not every one), so a subscriber
# starved of CPU misses some (CI's 2 cores: 1 of 541, and 9 of 525 in a slower environment); losing more
# than this share means the transport or the estimator is broken.
STATE_LOSS_SHARE = 0.05


def within_state_loss(results: dict) -> bool:
    return results["states_lost"] <= STATE_LOSS_SHARE * max(1, results["states"])


def _numbers(deployment: Deployment, memory: dict[str, list[float]], crashed: list[str], minutes: float) -> dict:
    states = [v for v in deployment.recorder["state"].values if v is not None]
    gaps, lost, runs = 0, 0, 1
    for (seq, _, _), (next_seq, _, _) in zip(states, states[1:]):
        if next_seq == 0:
            runs += 1
        elif next_seq != seq + 1:
            gaps += 1
            lost += max(0, next_seq - seq - 1)
    frames = [v for v in deployment.recorder["frame"].values if v is not None]
    delays = [(arrival - stamp) * 1e3 for _, stamp, arrival in states]
    return {
        "minutes": minutes, "crashed": crashed, "tracebacks": deployment.tracebacks(),
        "states": len(states), "estimator_runs": runs, "state_seq_gaps": gaps, "states_lost": lost,
        "frames": len(frames), "frames_not_estimated": max(0, len(frames) - len(states)),
        "goals": len(deployment.recorder["goal"].times), "goals_beyond_limits": deployment.goals_beyond_limits(),
        "moves": len(deployment.commander.moves), "moves_failed": sum(c != 0 for c in deployment.commander.moves),
        "state_delay_ms_median": statistics.median(delays) if delays else None,
        "memory_growth_mb": {name: round(sizes[-1] - sizes[0], 1) for name, sizes in memory.items() if len(sizes) > 1},
        "memory_mb": {name: round(sizes[-1], 1) for name, sizes in memory.items() if sizes},
    }


def table(results: dict) -> str:
    faults = results["faults"]
    holds = [f["hold_after_deadline_ms"] for f in faults if "hold_after_deadline_ms" in f]
    rows = [("length", f"{results['minutes']:g} min"),
            ("services that exited by themselves", str(len(results["crashed"]))),
            ("tracebacks in the logs", str(sum(results["tracebacks"].values()))),
            ("states published / estimator runs", f"{results['states']} / {results['estimator_runs']}"),
            ("state seq gaps within a run / states lost in them", f"{results['state_seq_gaps']} / {results['states_lost']}"),
            ("camera frames seen / not estimated (skipped as stale or while busy)",
             f"{results['frames']} / {results['frames_not_estimated']}"),
            ("goals on the servo bus / beyond the limits", f"{results['goals']} / {results['goals_beyond_limits']}"),
            ("moves (fidex move runs) / failed", f"{results['moves']} / {results['moves_failed']}"),
            ("faults injected", ", ".join(f"{r} {sum(f['role'] == r for f in faults)}" for r in ROLES)),
            ("recovered", f"{sum(bool(f.get('recovered')) for f in faults)} of {len(faults)}")]
    for role in ROLES:
        mine = [f for f in faults if f["role"] == role and f.get("recovered")]
        if mine:
            rows.append((f"{role} restart: first output / others using it (median s)",
                         f"{statistics.median(f['startup_s'] for f in mine):.1f} / "
                         f"{statistics.median(f['others_resumed_s'] for f in mine):.2f}"))
    if holds:
        rows.append(("actuator hold after the watchdog's deadline (median, max ms)",
                     f"{statistics.median(holds):.0f}, {max(holds):.0f}"))
    if results["state_delay_ms_median"] is not None:
        rows.append(("image arrival to state received by a subscriber (median ms)",
                     f"{results['state_delay_ms_median']:.1f}"))
    for name, growth in sorted(results["memory_growth_mb"].items()):
        rows.append((f"memory growth, {name}", f"{growth:+.1f} MB (now {results['memory_mb'][name]:.0f} MB)"))
    return "\n".join(["| what | measured |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scripts.soak", description=__doc__.split("\n\n")[0],
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=2.0, help="soak length (default: %(default)s)")
    parser.add_argument("--fault-every", type=float, default=25.0, metavar="S",
                        help="seconds between injected process kills (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="which faults, in which order (default: %(default)s)")
    parser.add_argument("--secure", type=Path, metavar="DIR", help="run every link over mutual TLS (fidex certs DIR)")
    parser.add_argument("--resolution", default="640x360", metavar="WxH", help="camera size (default: %(default)s)")
    parser.add_argument("--out", type=Path, help="logs folder (default: a temporary one)")
    parser.add_argument("--json", type=Path, help="also write the numbers as JSON here")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.fault_every <= 0:
        print("soak: --minutes and --fault-every must be positive", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="fidex-soak-"))
    begun = time.monotonic()

    def say(line: str) -> None:
        print(f"[{time.monotonic() - begun:6.1f} s] {line}", file=sys.stderr, flush=True)

    say(f"logs in {out / 'logs'}")
    results = soak(args.minutes, out, args.fault_every, args.seed, args.secure, say, args.resolution)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    healthy = (not results["crashed"] and not results["tracebacks"] and within_state_loss(results)
               and results["goals_beyond_limits"] == 0 and all(f.get("recovered") for f in results["faults"]))
    return 0 if healthy else 1


if __name__ == "__main__":
    sys.exit(main())
