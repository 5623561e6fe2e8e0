"""Latency of the live ROS 2 node (`momobs ros2`): joint_states in -> ~/external_torque out.

A publisher at 1 kHz (a thread of this process, header.stamp = the system clock just before
each publish) sends arm7 JointStates to two nodes, each in its own process, taking turns
(interleaved rounds, so background load falls on both alike):

- `momobs ros2` on the shipped tuned arm7 gains (SOSML) with thresholds (every output topic:
  ~/external_torque, ~/collision, ~/collision_joints, and ~/wrench with --wrench), and
- the baseline: a bare rclpy node that republishes each message it receives, unchanged
  (the same QoS: best effort, depth 100, as the node's default).

Latency = the listener's DDS reception time of the output (rclpy's MessageInfo
received_timestamp, taken by the middleware, not by Python) - the input's stamp, per message;
dropped = inputs without an output. Also the node's own callback time (its /diagnostics
callback_us_p99, largest over its reports).

    python benchmarks/ros2_latency.py --duration 60 [--wrench] [--rounds 3]

Discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a random
domain.
"""

from __future__ import annotations

import argparse
import array
import os
import platform
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="momobs-ros-log-"))

ROOT = Path(__file__).resolve().parents[1]
GAINS = ROOT / "momobs_jax" / "studies" / "tuned" / "arm7_contact_impact.json"

ECHO = """
import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
rclpy.init()
node = Node("echo")
qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                 reliability=ReliabilityPolicy.BEST_EFFORT)
pub = node.create_publisher(JointState, "~/external_torque", 10)
node.create_subscription(JointState, "echo_in", pub.publish, qos)
try:
    rclpy.spin(node)
except BaseException:
    pass
"""


def percentiles(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p99.9": float("nan"),
                "max": float("nan")}  # fmt: skip
    p = np.percentile(x, [50, 99, 99.9])
    return {"p50": p[0], "p99": p[1], "p99.9": p[2], "max": float(x.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s per node (60)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (3)")
    ap.add_argument("--rate", type=float, default=1000.0, help="Hz (1000)")
    ap.add_argument("--wrench", action="store_true", help="also subscribe ~/wrench")
    args = ap.parse_args()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    import momobs_jax as mo
    from momobs_jax.export import to_ros2

    domain = random.randint(1, 100)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    arm = mo.load_robot("arm7")
    params = Path(tempfile.mkdtemp()) / "observer.yaml"
    text = to_ros2(str(GAINS), robot="arm7", thresholds=3.0)
    params.write_text(
        text + "    input:\n      late_after: 0.0\n    diagnostics:\n      period: 1.0\n"
    )
    node_cmd = [sys.executable, "-m", "momobs_jax.apps.cli", "ros2", str(GAINS), "--robot",
                "arm7", "--params-file", str(params)]  # fmt: skip
    procs = [
        subprocess.Popen(
            node_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        ),
        subprocess.Popen(
            [sys.executable, "-c", ECHO],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        ),
    ]
    rclpy.init(domain_id=domain)
    client = Node("bench_client")
    got: dict[str, dict[int, int]] = {"node": {}, "echo": {}}
    callback_p99: list[float] = []

    def listener(target):
        box = got[target]

        def on(msg, info):
            s = msg.header.stamp
            box[s.sec * 1_000_000_000 + s.nanosec] = info["received_timestamp"]

        return on

    def on_diag(msg):
        for st in msg.status:
            for kv in st.values:
                if kv.key == "callback_us_p99":
                    callback_p99.append(float(kv.value))

    client.create_subscription(
        JointState, "/momobs_observer/external_torque", listener("node"), 1000
    )
    client.create_subscription(JointState, "/echo/external_torque", listener("echo"), 1000)
    client.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    if args.wrench:
        from geometry_msgs.msg import WrenchStamped

        client.create_subscription(WrenchStamped, "/momobs_observer/wrench", lambda m: None, 1000)
    pubs = {"node": client.create_publisher(JointState, "joint_states", 100),
            "echo": client.create_publisher(JointState, "echo_in", 100)}  # fmt: skip
    ex = SingleThreadedExecutor()
    ex.add_node(client)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    t0 = time.monotonic()
    while not (pubs["node"].get_subscription_count() and pubs["echo"].get_subscription_count()
               and client.count_publishers("/momobs_observer/external_torque")
               and client.count_publishers("/echo/external_torque")):  # fmt: skip
        if time.monotonic() - t0 > 120 or procs[0].poll() is not None:
            print("the node did not come up:", procs[0].poll(), file=sys.stderr)
            for p in procs:
                p.kill()
            return 1
        time.sleep(0.05)
    time.sleep(1.0)
    print(f"nodes up after {time.monotonic() - t0:.1f} s (domain {domain})", flush=True)

    q0 = arm.mj_model.key_qpos[0]
    names = list(arm.joint_names)
    sent: dict[str, list[int]] = {"node": [], "echo": []}
    load_before = os.getloadavg()
    period = 1.0 / args.rate
    per_round = args.duration / args.rounds
    k = 0

    def burst(target: str, seconds: float) -> None:
        nonlocal k
        pub, stamps = pubs[target], sent[target]
        msg = JointState()
        msg.name = names
        n = int(round(seconds * args.rate))
        start = time.perf_counter()
        for i in range(n):
            deadline = start + i * period
            wait = deadline - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            t = k * period
            q = q0 + 0.2 * np.sin(2 * np.pi * 0.5 * t + np.arange(7))
            qd = 0.2 * np.pi * np.cos(2 * np.pi * 0.5 * t + np.arange(7))
            msg.position = array.array("d", q.tobytes())
            msg.velocity = array.array("d", qd.tobytes())
            msg.effort = array.array("d", bytes(56))
            ns = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            pub.publish(msg)
            stamps.append(ns)
            k += 1
        time.sleep(0.5)  # the last outputs in

    for r in range(args.rounds):
        for target in ("echo", "node") if r % 2 == 0 else ("node", "echo"):
            burst(target, per_round)
    load_after = os.getloadavg()
    time.sleep(1.5)  # a last diagnostics report
    ex.shutdown(2)
    client.destroy_node()
    rclpy.try_shutdown()
    procs[0].send_signal(2)
    procs[1].send_signal(2)
    try:
        _, err = procs[0].communicate(timeout=20)
    except subprocess.TimeoutExpired:
        procs[0].kill()
        _, err = procs[0].communicate()
    procs[1].wait(timeout=20)

    rows = {}
    for target in ("echo", "node"):
        lat = np.array([(got[target][s] - s) * 1e-3 for s in sent[target] if s in got[target]])
        rows[target] = {**percentiles(lat), "sent": len(sent[target]),
                        "dropped": len(sent[target]) - lat.size}  # fmt: skip
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    print(f"\nmomobs ros2 latency, joint_states -> ~/external_torque, {args.rate:g} Hz, "
          f"{args.duration:g} s per node in {args.rounds} interleaved rounds, "
          f"{'with' if args.wrench else 'without'} a ~/wrench subscriber")  # fmt: skip
    print(f"machine: {platform.machine()} {cpu}, {os.cpu_count()} CPUs; load average "
          f"{load_before[0]:.2f} before, {load_after[0]:.2f} after; Python {platform.python_version()}")  # fmt: skip
    print(f"gains: {GAINS.name} (SOSML, 7 joints), thresholds 3 N·m; Fast DDS, localhost\n")
    print("| | p50 (µs) | p99 (µs) | p99.9 (µs) | max (µs) | sent | dropped |")
    print("|---|---|---|---|---|---|---|")
    for target, label in (("echo", "bare rclpy echo node (baseline)"), ("node", "`momobs ros2`")):
        r = rows[target]
        print(f"| {label} | {r['p50']:.0f} | {r['p99']:.0f} | {r['p99.9']:.0f} | {r['max']:.0f} "
              f"| {r['sent']} | {r['dropped']} |")  # fmt: skip
    e, n = rows["echo"], rows["node"]
    print(f"\nratio node / echo: p50 {n['p50'] / e['p50']:.2f}, p99 {n['p99'] / e['p99']:.2f}; "
          f"node's callback (its /diagnostics, largest p99 of its 1 s reports): "
          f"{max(callback_p99) if callback_p99 else float('nan'):.0f} µs")  # fmt: skip
    ok = n["p99"] <= 1000 and n["dropped"] == 0
    print(f"targets (p99 <= 1 ms, 0 dropped): {'met' if ok else 'NOT met'}")
    if procs[0].returncode not in (0, None):
        print(f"node exit code {procs[0].returncode}: {err[-500:]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
