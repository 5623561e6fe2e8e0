"""`momobs ros2`: the observer as a live ROS 2 node, through Fast DDS (rclpy from pip, no
mock of ROS). A simulated arm7 run with a contact, written as a rosbag2, is played into the
node: its estimates are `momobs replay`'s on the same bag. NaN, a missing joint, reordered
names, repeated and reordered stamps and a 100 ms stall are survived and counted; the
treatment of each bad message is checked in plain Python against the observer fed the
repaired sequence; bad arguments, gains and parameters are refused in one line (exit 2)
before any node exists.

Every test gets its own ROS domain (a range per xdist worker, a random id in it) and ROS
discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), so parallel
workers never see each other's nodes."""

import array
import contextlib
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # before rclpy starts DDS
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="momobs-ros-log-"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402

import momobs_jax as mo  # noqa: E402
from momobs_jax import logs  # noqa: E402
from momobs_jax.apps import replay as replay_app  # noqa: E402
from momobs_jax.apps import ros2_node  # noqa: E402
from momobs_jax.apps.cli import build_parser, main  # noqa: E402

T = 800  # 0.8 s at 1 kHz
NS = 1_000_000  # one period, ns
THRESHOLD = 3.0


def domain_id() -> int:
    """A ROS domain of this xdist worker's own range (1-25, 26-50, ...), at random in it."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:]
    w = int(worker) if worker.isdigit() else 0
    return 1 + 25 * (w % 4) + random.randrange(25)


@pytest.fixture(scope="module")
def arm_log(tmp_path_factory):
    """arm7 swinging under a 1 kg mass-spring load on link 7 from 0.1 s and a 2 N·m bump on
    joint 4 at 0.5 s (MuJoCo C, float64, the paper's noise), its bag, FO gains with
    thresholds, and `momobs replay`'s estimate on the bag (float64)."""
    import jax
    from conftest import load_and_bump

    root = tmp_path_factory.mktemp("ros2")
    with jax.enable_x64(True):
        arm = mo.load_robot("arm7")
        ref, dist = load_and_bump(arm, T)
        run = mo.simulate(arm, ref, dist, jax.random.PRNGKey(0), noise=mo.PAPER_NOISE,
                          wrench_body="link7", simulator="mujoco")  # fmt: skip
        run = jax.tree_util.tree_map(np.asarray, run)
        t = np.arange(T) * 1e-3  # uniform stamps: replay resamples nothing
        log = logs.make_log(t, run.q_mes, run.qd_mes, run.tau_mes, None, arm.joint_names, "sim")
        bag = logs.write_rosbag(log, root / "bag")
        gains = root / "fo.json"
        gains.write_text(json.dumps({"observer": "FO", "joints": 7, "K": [25.0] * 7,
                                     "thresholds": [THRESHOLD] * 7}))  # fmt: skip
        argv = ["replay", str(bag), "--robot", "arm7", "--gains", str(gains), "--dt", "0.001",
                "--quiet", "0:0.4"]  # fmt: skip
        replayed = replay_app.replay_estimates(build_parser().parse_args(argv))
    assert replayed.tau_ext.dtype == np.float64 and replayed.tau_ext.shape == (T, 7)
    assert replayed.prepared.velocities == "logged"  # the bag's, as the node sees them
    ARM7.append(replayed.robot)
    return {"root": root, "bag": bag, "gains": gains, "log": log, "replay": replayed}


ARM7: list = []  # arm7 in float64, loaded once: the nodes share its compiled wrench


def prepared_for(gains, *ros, params=None):
    """``momobs ros2 GAINS --robot arm7 [--params-file F] [--ros-args ...]`` prepared, on the
    module's arm7 (the same model as the one prepare loads)."""
    argv = ["ros2", str(gains), "--robot", "arm7"]
    if params is not None:
        argv += ["--params-file", str(params)]
    if ros:
        argv += ["--ros-args", *ros]
    p = ros2_node.prepare(build_parser().parse_args(argv))
    return p._replace(robot=ARM7[0]) if ARM7 else p


@contextlib.contextmanager
def running(prepared, domain):
    """The node of ``prepared`` (:func:`ros2_node.create_node`, as `momobs ros2` makes it),
    spun by its own executor in a thread, in its own context on ``domain``."""
    ctx = rclpy.Context()
    rclpy.init(args=prepared.ros_args, context=ctx, domain_id=domain)
    node = ros2_node.create_node(prepared, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        yield node
    finally:
        ex.shutdown(5)  # the spin ends, then the node, then the context
        th.join(5)
        node.destroy_node()
        ctx.try_shutdown()


class Client:
    """The other side: a publisher on joint_states, subscribers to every output."""

    def __init__(self, domain, node="/momobs_observer"):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = Node("test_client", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.tau, self.names, self.wrench, self.hit, self.which, self.diag = {}, {}, {}, {}, {}, []
        sub = self.node.create_subscription
        sub(JointState, f"{node}/external_torque", self._tau, 1000)
        sub(WrenchStamped, f"{node}/wrench", self._wrench, 1000)
        sub(Bool, f"{node}/collision", lambda m: self.hit.setdefault(len(self.hit), m.data), 1000)
        sub(JointState, f"{node}/collision_joints", self._which, 1000)
        sub(DiagnosticArray, "/diagnostics", self.diag.append, 100)
        self.pub = self.node.create_publisher(JointState, "joint_states", 1000)
        self.topic = f"{node}/external_torque"

    @staticmethod
    def _ns(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def _tau(self, m):
        self.tau[self._ns(m)] = np.array(m.effort)
        self.names[self._ns(m)] = list(m.name)

    def _wrench(self, m):
        f, t = m.wrench.force, m.wrench.torque
        self.wrench[self._ns(m)] = (m.header.frame_id, np.array([f.x, f.y, f.z, t.x, t.y, t.z]))

    def _which(self, m):
        self.which[self._ns(m)] = (list(m.name), np.array(m.effort))

    def spin_until(self, done, timeout=10.0):
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.002)
        return done()

    def connect(self):
        assert self.spin_until(lambda: self.pub.get_subscription_count() >= 1
                               and self.node.count_publishers(self.topic) >= 1)  # fmt: skip
        time.sleep(0.3)  # both ends matched, not only seen in the graph

    def send(self, stamp_ns, names, position, velocity, effort):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        m.name = list(names)
        m.position = array.array("d", np.asarray(position, np.float64).tobytes())
        m.velocity = array.array("d", np.asarray(velocity, np.float64).tobytes())
        m.effort = array.array("d", np.asarray(effort, np.float64).tobytes())
        self.pub.publish(m)

    def close(self):
        self.ex.shutdown(1)
        self.node.destroy_node()
        self.ctx.try_shutdown()

    def counters(self) -> dict:
        """The last diagnostics report's counters."""
        (status,) = self.diag[-1].status
        return {v.key: v.value for v in status.values}


def play_bag(client, bag, window=20):
    """Every JointState of ``bag`` (read with rosbags), published as recorded, at most
    ``window`` ahead of the node's estimates (reliable QoS: none is lost)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    sent = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert client.spin_until(lambda: len(client.tau) >= len(sent) - window)
            client.send(stamp, msg.name, msg.position, msg.velocity, msg.effort)
            sent.append(stamp)
    assert client.spin_until(lambda: len(client.tau) >= len(sent)), (len(client.tau), len(sent))
    return sent


# --- the node against `momobs replay` ---------------------------------------------------------
@pytest.mark.slow
def test_node_estimates_equal_replay_on_the_same_bag(arm_log):
    """The bag played into the node: one estimate per message, stamped as its input, equal to
    `momobs replay`'s (float64; the first-order observer, the C runtime against XLA's
    rollout: documented to 1e-12 in docs/export.md), with collision flags at the gains
    file's thresholds and the wrench at link7 in link7's frame."""
    import jax
    import mujoco

    prepared = prepared_for(arm_log["gains"], "-p", "input.reliability:=reliable",
                            "-p", "input.late_after:=0.0")  # fmt: skip
    domain = domain_id()
    with running(prepared, domain) as node:
        client = Client(domain)
        try:
            client.connect()
            sent = play_bag(client, arm_log["bag"])
            assert client.spin_until(lambda: len(client.wrench) >= len(sent) - 5, 5)
            assert client.spin_until(lambda: len(client.which) >= len(sent), 5)
        finally:
            client.close()
        counters = node.live.counters.as_dict()
    assert sent == [k * NS for k in range(T)]
    assert counters["received"] == counters["accepted"] == T
    got = np.stack([client.tau[s] for s in sent])
    want = arm_log["replay"].tau_ext
    assert np.abs(want).max() > 2.0  # the load and the bump are there to be estimated
    assert np.abs(got - want).max() < 1e-9
    assert client.names[sent[0]] == list(prepared.robot.joint_names)
    # ~/collision_joints: the joints above the thresholds, with their estimates
    for s, row in zip(sent, got, strict=True):
        names, effort = client.which[s]
        assert names == [n for n, x in zip(prepared.robot.joint_names, row, strict=True)
                         if abs(x) > THRESHOLD]  # fmt: skip
        np.testing.assert_array_equal(effort, row[np.abs(row) > THRESHOLD])
    assert any(client.which[s][0] for s in sent)  # the load is detected
    # ~/wrench: momobs_jax.sim.estimation.wrench at link7's centre of mass (world axes),
    # in link7's frame, the torque moved to its origin
    arm = prepared.robot
    q = arm_log["log"].q
    with jax.enable_x64(True):
        world = np.asarray(mo.wrench(arm, q, want, body="link7"))
    data = mujoco.MjData(arm.mj_model)
    b = arm.body_id("link7")
    checked = 0
    for k, s in enumerate(sent):
        if s not in client.wrench:
            continue
        frame, w = client.wrench[s]
        assert frame == "link7"
        data.qpos[:] = q[k]
        mujoco.mj_kinematics(arm.mj_model, data)
        R = data.xmat[b].reshape(3, 3)
        np.testing.assert_allclose(R @ w[:3], world[k, :3], atol=1e-8)
        lever = np.cross(data.xipos[b] - data.xpos[b], world[k, :3])
        np.testing.assert_allclose(R @ w[3:], world[k, 3:] + lever, atol=1e-8)
        checked += 1
    assert checked >= T - 5


# --- bad messages, live --------------------------------------------------------------------------
def _stream(log, k):
    return list(log.joints), log.q[k], log.qd[k], log.tau[k]


def test_node_survives_nan_missing_joint_reordering_repeats_and_a_stall(arm_log):
    """One stream with every kind of trouble (below); the node keeps publishing finite
    estimates, equal to the plain-Python core's on the same messages, and its diagnostics
    count each kind."""
    log = arm_log["log"]
    order = [3, 0, 6, 1, 5, 2, 4]

    def message(k, *, nan=False, drop_joint=False, reorder=False):
        names, q, qd, tau = _stream(log, k)
        q = q.copy()
        if nan:
            q[2] = np.nan
        if drop_joint:
            keep = [j for j in range(7) if j != 3]
            return [names[j] for j in keep], q[keep], qd[keep], tau[keep]
        if reorder:  # the robot's joints in another order, and a gripper finger (NaN: ignored)
            names = [names[j] for j in order] + ["finger_joint"]
            pick = lambda x: np.append(x[order], np.nan)  # noqa: E731
            return names, pick(q), pick(qd), pick(tau)
        return names, q, qd, tau

    plan = []  # (stamp, message)
    for k in range(250):
        if 100 < k < 200:
            continue  # the sensor stops for 100 ms (the node sees a 100-period gap)
        m = message(k, nan=k == 40, drop_joint=k == 50, reorder=k >= 60)
        if k == 81:
            plan.append((82 * NS, message(82, reorder=True)))  # 82 before 81: 81 out of order
        if k == 82:
            continue
        plan.append((k * NS, m))
        if k == 70:
            plan.append((k * NS, m))  # sent twice
    prepared = prepared_for(
        arm_log["gains"], "-p", "input.reliability:=reliable", "-p", "input.late_after:=0.0",
        "-p", "diagnostics.period:=0.1",
    )  # fmt: skip
    domain = domain_id()
    with running(prepared, domain) as node:
        client = Client(domain)
        try:
            client.connect()
            for i, (stamp, m) in enumerate(plan):
                client.send(stamp, *m)
                if i % 10 == 9:  # at most 10 ahead of the node
                    assert client.spin_until(lambda i=i: node.live.counters.received >= i + 1)
                if stamp == 100 * NS:
                    assert client.spin_until(lambda: 100 * NS in client.tau)
                    time.sleep(0.1)  # and a 100 ms stall of the wall clock
            assert client.spin_until(lambda: 249 * NS in client.tau)
            n_diag = len(client.diag)
            assert client.spin_until(lambda: len(client.diag) > n_diag + 1, 3)
        finally:
            client.close()
    c = client.counters()
    assert c["received"] == str(len(plan))
    expected = {"nonfinite": 1, "missing_joint": 1, "repeated": 1, "out_of_order": 1,
                "gap_resets": 1, "malformed": 0, "refused": 0, "clock_resets": 0,
                "held_periods": 2 + 1}  # fmt: skip
    assert {k: int(c[k]) for k in expected} == expected
    assert int(c["accepted"]) == len(plan) - 4
    assert all(np.isfinite(v).all() for v in client.tau.values())
    assert len(client.tau) == len(plan) - 4
    # the same messages through the plain-Python core: the same estimates, bit for bit
    core = ros2_node.LiveObserver(prepared)
    ref = {}
    for stamp, m in plan:
        e = core.process(stamp, *m)
        if e is not None:
            ref[stamp] = e.tau_ext
    assert ref.keys() == client.tau.keys()
    for s in ref:
        np.testing.assert_array_equal(client.tau[s], ref[s])
    assert client.names[249 * NS] == list(prepared.robot.joint_names)  # the robot's order
    levels = {d.status[0].level for d in client.diag}
    assert b"\x01" in levels  # WARN while trouble came in


# --- the treatment of each bad message, in plain Python -----------------------------------------
@pytest.fixture(scope="module")
def core_prepared(arm_log):
    return prepared_for(arm_log["gains"], "-p", "input.late_after:=0.05", "-p",
                        "input.max_gap:=5", "-p", "input.restart_after:=3")  # fmt: skip


def _online(prepared):
    from momobs_jax.export import OnlineObserver

    return OnlineObserver(prepared.deployment, robot=prepared.robot)


def test_dropped_and_missing_samples_are_held_and_long_gaps_reset(arm_log, core_prepared):
    """Each kind against the observer fed the repaired sequence: a dropped sample (NaN,
    missing joint, malformed, repeated, out of order) is a gap; a gap of k <= max_gap periods
    holds the last accepted sample over the k - 1 missing ones; a longer one resets (the next
    estimates are a fresh observer's); reordered names with extra joints change nothing."""
    log = arm_log["log"]
    core = ros2_node.LiveObserver(core_prepared)
    ref = _online(core_prepared)
    names = list(log.joints)
    perm = [6, 5, 4, 3, 2, 1, 0]
    got, want = [], []
    k = 0
    held = None
    for k in range(60):
        q, qd, tau = log.q[k], log.qd[k], log.tau[k]
        if k in (10, 11):  # two dropped: an infinite effort, then no velocities
            if k == 10:
                bad = core.process(k * NS, names, q, qd, np.where(np.arange(7) == 1, np.inf, tau))
            else:
                bad = core.process(k * NS, names, q, [], tau)
            assert bad is None
            ref.step(*held)  # what the node does: the last accepted sample, held
            continue
        if k == 20:  # a missing joint, then a name twice
            assert core.process(k * NS, names[:6], q[:6], qd[:6], tau[:6]) is None
            assert core.process(k * NS, names[:6] + names[:1], q, qd, tau) is None
            ref.step(*held)
            continue
        if k == 30:  # 30 comes after 31: 31 held over 30's period, 30 out of order
            e = core.process(31 * NS, names, log.q[31], log.qd[31], log.tau[31])
            ref.step(*held)
            got.append(e.tau_ext)
            want.append(ref.step(log.q[31], log.qd[31], log.tau[31]).tau_ext)
            assert core.process(30 * NS, names, q, qd, tau) is None
            held = (log.q[31], log.qd[31], log.tau[31])
            continue
        if k == 31:
            assert core.process(31 * NS, names, q, qd, tau) is None  # repeated
            continue
        n = [names[j] for j in perm] + ["extra"]
        e = core.process(k * NS, n, np.append(q[perm], 9.0), np.append(qd[perm], 9.0),
                         np.append(tau[perm], np.nan))  # fmt: skip
        got.append(e.tau_ext)
        want.append(ref.step(q, qd, tau).tau_ext)
        held = (q, qd, tau)
    np.testing.assert_array_equal(np.stack(got), np.stack(want))
    c = core.counters
    assert (c.nonfinite, c.malformed, c.missing_joint, c.out_of_order, c.repeated) == (
        1,
        2,
        1,
        1,
        1,
    )
    assert c.held_periods == 4 and c.gap_resets == 0
    # a gap of 6 periods > max_gap = 5: reset, then a fresh observer's estimates
    fresh = _online(core_prepared)
    for k in range(65, 75):
        e = core.process(k * NS, names, log.q[k], log.qd[k], log.tau[k])
        np.testing.assert_array_equal(
            e.tau_ext, fresh.step(log.q[k], log.qd[k], log.tau[k]).tau_ext
        )
    assert c.gap_resets == 1 and c.held_periods == 4
    # exactly max_gap periods: held, not reset
    e = core.process(79 * NS, names, log.q[79], log.qd[79], log.tau[79])
    assert e is not None and c.gap_resets == 1 and c.held_periods == 8


def test_a_restarted_clock_resets_and_late_messages_are_counted_and_used(arm_log, core_prepared):
    log = arm_log["log"]
    core = ros2_node.LiveObserver(core_prepared)
    names = list(log.joints)
    base = 10**18
    for k in range(20):
        now = base + k * NS + (80 * NS if k == 12 else 0)  # 12 received 80 ms after its stamp
        assert core.process(base + k * NS, names, log.q[k], log.qd[k], log.tau[k], now) is not None
    assert core.counters.late == 1 and core.counters.accepted == 20
    # the sender restarts from stamp 0: two dropped as out of order, the third resets
    fresh = _online(core_prepared)
    for k in range(5):
        e = core.process(k * NS, names, log.q[k], log.qd[k], log.tau[k])
        if k < 2:
            assert e is None
        else:  # from the third on: a fresh observer's, from this sample
            want = fresh.step(log.q[k], log.qd[k], log.tau[k]).tau_ext
            np.testing.assert_array_equal(e.tau_ext, want)
    c = core.counters
    assert (c.out_of_order, c.clock_resets) == (2, 1)


def test_a_sample_the_checked_step_refuses_is_dropped_and_the_state_kept(arm_log, core_prepared):
    log = arm_log["log"]
    core = ros2_node.LiveObserver(core_prepared)
    ref = _online(core_prepared)
    names = list(log.joints)
    for k in range(5):
        a = core.process(k * NS, names, log.q[k], log.qd[k], log.tau[k]).tau_ext
        np.testing.assert_array_equal(a, ref.step(log.q[k], log.qd[k], log.tau[k]).tau_ext)
    huge = np.full(7, 1e300)  # finite, but M qd overflows
    assert core.process(5 * NS, names, log.q[5], huge, log.tau[5]) is None
    assert core.counters.refused == 1
    ref.step(log.q[4], log.qd[4], log.tau[4])  # held over the refused one's period
    e = core.process(6 * NS, names, log.q[6], log.qd[6], log.tau[6])
    assert np.isfinite(e.tau_ext).all()
    np.testing.assert_array_equal(e.tau_ext, ref.step(log.q[6], log.qd[6], log.tau[6]).tau_ext)


@pytest.mark.parametrize(
    "point", [pytest.param({"body": "link5"}, marks=pytest.mark.slow), {"site": "ee"}]
)
def test_the_wrench_is_the_librarys_moved_to_the_frame(arm_log, tmp_path, point):
    """The node's per-sample wrench (MuJoCo C's Jacobian) against
    momobs_jax.sim.estimation.wrench (MJX, float64), rotated into the body's or site's
    frame (a body's torque about its origin), on samples of the simulated run."""
    import jax
    import mujoco

    ((kind, name),) = point.items()
    params = _params(tmp_path, f"wrench:\n  {kind}: {name}\n  damping: 0.01")
    live = ros2_node.LiveObserver(prepared_for(arm_log["gains"], params=params))
    arm = live.robot
    rng = np.random.default_rng(0)
    ks = rng.choice(T, 12, replace=False)
    q = arm_log["log"].q[ks]
    tau = rng.normal(0.0, 5.0, (12, 7))
    with jax.enable_x64(True):
        world = np.asarray(mo.wrench(arm, q, tau, damping=0.01, **point))
    data = mujoco.MjData(arm.mj_model)
    for i in range(12):
        w = live.wrench(q[i], tau[i])
        data.qpos[:] = q[i]
        mujoco.mj_kinematics(arm.mj_model, data)
        if kind == "site":
            s = arm.site_id(name)
            R, shift = data.site_xmat[s].reshape(3, 3), np.zeros(3)
        else:
            b = arm.body_id(name)
            R = data.xmat[b].reshape(3, 3)
            shift = np.cross(data.xipos[b] - data.xpos[b], world[i, :3])
        np.testing.assert_allclose(R @ w[:3], world[i, :3], atol=1e-9 * np.abs(world).max())
        np.testing.assert_allclose(R @ w[3:], world[i, 3:] + shift, atol=1e-9 * np.abs(world).max())


def test_diagnostic_levels():
    before = ros2_node.InputCounters().as_dict()
    now = dict(before, received=10, accepted=10)
    assert ros2_node.diagnostic_level(before, before)[0] == 3  # stale
    assert ros2_node.diagnostic_level(before, now) == (0, "10 samples")
    level, text = ros2_node.diagnostic_level(before, dict(now, accepted=8, nonfinite=2))
    assert level == 1 and "nonfinite 2" in text
    assert ros2_node.diagnostic_level(before, dict(now, accepted=0))[0] == 2


# --- refused before any node starts -------------------------------------------------------------
@pytest.fixture
def no_node(monkeypatch):
    """`momobs ros2` must fail before a node is made: making one fails the test."""

    def boom(*a, **k):
        raise AssertionError("a node was started")

    monkeypatch.setattr(ros2_node, "create_node", boom)
    monkeypatch.setattr(ros2_node, "_rclpy", boom)


def _one_line(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("momobs ros2: error: ") and "\n" not in err, err
    for f in fragments:
        assert f in err, (f, err)
    return err


def _params(tmp_path, body: str, node="/momobs_observer"):
    f = tmp_path / "observer.yaml"
    f.write_text(f"{node}:\n  ros__parameters:\n" + "".join(
        f"    {line}\n" for line in body.strip().splitlines()))  # fmt: skip
    return f


BAD_PARAMS = [
    ("input:\n  max_gap: 0", "input.max_gap"),
    ("input:\n  max_gap: 2.5", "input.max_gap"),
    ("input:\n  late_after: -1.0", "input.late_after"),
    ("input:\n  reliability: sometimes", "input.reliability"),
    ("input:\n  queue_depth: true", "input.queue_depth"),
    ("diagnostics:\n  period: .nan", "diagnostics.period"),
    ("dt: fast", "dt"),
    ("dt: -0.001", "dt"),
    ("gains:\n  K: [25.0, 25.0]", "gains.K"),
    ("gains:\n  K: [30.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0]", "gains.K"),
    ("gains:\n  S1: [1.0]", "gains.S1"),
    ("observer: SOSML", "observer"),
    ("joints: 6", "joints"),
    ("joint_names: [a, b, c, d, e, f, g]", "joint_names"),
    ("detection:\n  thresholds: [1.0, -2.0]", "detection.thresholds"),
    ("detection:\n  thresholds: [.inf]", "detection.thresholds"),
    ("detection:\n  enabled: true\n  threshold_source: x", "detection.thresholds"),
    ("friction:\n  v_c: [0.0]", "friction.v_c"),
    ("wrench:\n  body: link99", "wrench.body"),
    ("wrench:\n  site: nowhere", "wrench.site"),
    ("wrench:\n  frame_id: 'a b'", "wrench.frame_id"),
    ("max_gapp: 3", "max_gapp"),
]


@pytest.mark.parametrize("body, key", BAD_PARAMS)
def test_nonsense_parameters_refused_naming_the_key(arm_log, tmp_path, capsys, no_node, body, key):
    params = _params(tmp_path, body)
    argv = ["ros2", str(arm_log["gains"]), "--robot", "arm7", "--params-file", str(params)]
    assert main(argv) == 2
    _one_line(capsys, key, str(params))


def test_bad_arguments_refused_in_one_line(arm_log, tmp_path, capsys, no_node):
    gains = str(arm_log["gains"])
    assert main(["ros2", str(tmp_path / "missing.json"), "--robot", "arm7"]) == 2
    _one_line(capsys, "missing.json", "no such file")
    # a robot whose joints are not the gains' (a 2-joint arm; then 7 joints of other names)
    two = tmp_path / "two.xml"
    two.write_text(
        '<mujoco><worldbody><body name="a"><joint name="j1" axis="0 0 1"/><geom size="0.1" '
        'mass="1"/><body name="b" pos="0 0 0.3"><joint name="j2" axis="0 1 0"/><geom '
        'size="0.1" mass="1"/></body></body></worldbody></mujoco>'
    )
    assert main(["ros2", gains, "--robot", str(two)]) == 2
    _one_line(capsys, "7 joints", "2")
    named = tmp_path / "named.json"
    named.write_text(json.dumps({**json.loads(arm_log["gains"].read_text()),
                                 "joint_names": [f"axis{i}" for i in range(7)]}))  # fmt: skip
    assert main(["ros2", str(named), "--robot", "arm7"]) == 2
    _one_line(capsys, "axis0", "joint1", "--force")
    assert main(["ros2", gains, "--robot", "arm8"]) == 2
    _one_line(capsys, "--robot arm8")
    assert main(["ros2", gains, "--robot", "arm7", "--params-file", str(tmp_path / "no.yaml")]) == 2
    _one_line(capsys, "--params-file", "no.yaml")
    assert main(["ros2", gains, "--robot", "arm7", "--node", "1bad"]) == 2
    _one_line(capsys, "'1bad'")
    # -p overrides are checked too, before the node starts
    assert main(["ros2", gains, "--robot", "arm7", "--ros-args", "-p", "input.max_gap:=0"]) == 2
    _one_line(capsys, "--ros-args -p", "input.max_gap")
    # a params file written for another node: which one, and how to run as it
    other = _params(tmp_path, "dt: 0.001", node="/panda/observer")
    assert main(["ros2", gains, "--robot", "arm7", "--params-file", str(other)]) == 2
    _one_line(capsys, "/panda/observer", "--node observer --namespace /panda")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("/momobs_observer: [\n")
    assert main(["ros2", gains, "--robot", "arm7", "--params-file", str(bad_yaml)]) == 2
    _one_line(capsys, "bad.yaml", "YAML")


def test_the_exported_params_file_is_read(arm_log, tmp_path):
    """`momobs export --to ros2`'s file, as written (a namespace and node name, thresholds,
    friction), gives the node its deployment; the node's own keys beside it."""
    from momobs_jax.export import to_ros2

    text = to_ros2(str(arm_log["gains"]), robot="arm7", thresholds=[2.0] * 7, node="obs",
                   namespace="/panda",
                   friction=mo.Friction(viscous=0.1, coulomb=0.2, v_c=0.01))  # fmt: skip
    text += "      wrench:\n        site: ee\n        frame_id: panda_hand\n"
    f = tmp_path / "observer.yaml"
    f.write_text(text)
    p = prepared_for(arm_log["gains"], "-r", "__ns:=/panda", "-r", "__node:=obs", params=f)
    assert (p.node, p.namespace) == ("obs", "/panda")
    assert p.deployment.thresholds.tolist() == [2.0] * 7
    assert p.deployment.friction.coulomb.tolist() == [0.2] * 7
    assert (p.settings.wrench_site, p.settings.wrench_frame) == ("ee", "panda_hand")
    assert p.ros_args[:4] == ["momobs", "--ros-args", "--params-file", str(f)]
    off = _params(tmp_path, "detection:\n  enabled: false")
    assert prepared_for(arm_log["gains"], params=off).deployment.thresholds is None


def test_params_file_patterns_follow_rcl():
    m = ros2_node._matches
    assert m("/**", "/momobs_observer") and m("/**", "/a/b/node")
    assert m("/**/node", "/node") and m("/**/node", "/a/b/node") and not m("/**/node", "/a/x")
    assert m("/a/*", "/a/node") and not m("/a/*", "/a/b/node") and m("/a/no*", "/a/node")
    assert m("/momobs_observer", "/momobs_observer") and not m("/obs", "/momobs_observer")


# --- the command itself, ros2-run style -------------------------------------------------------
@pytest.mark.slow
def test_momobs_ros2_command_with_ros_args(arm_log, tmp_path):
    """`momobs ros2 GAINS --robot arm7 --ros-args -r __node:=... -p ...` in its own process:
    the node comes up under the remapped name, answers joint_states, reports diagnostics at
    the -p period, and ends cleanly on SIGINT."""
    import signal

    domain = domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), MOMOBS_NO_CACHE="1")
    cmd = [sys.executable, "-m", "momobs_jax.apps.cli", "ros2", str(arm_log["gains"]),
           "--robot", "arm7", "--ros-args", "-r", "__node:=arm_observer", "-p",
           "diagnostics.period:=0.2", "-p", "input.late_after:=0.0"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)  # fmt: skip
    client = None
    try:
        client = Client(domain, node="/arm_observer")
        assert client.spin_until(lambda: client.node.count_publishers(client.topic) >= 1, 90)
        client.connect()
        log = arm_log["log"]
        for k in range(30):
            client.send(k * NS, *_stream(log, k))
            if not client.spin_until(lambda k=k: k * NS in client.tau, 5):
                # best-effort QoS may drop a sample on a loaded machine (seen once in CI, the
                # other worker running a notebook): send it again; a repeat is refused by stamp
                client.send(k * NS, *_stream(log, k))
                assert client.spin_until(lambda k=k: k * NS in client.tau, 20), k
        assert client.spin_until(lambda: len(client.diag) >= 2, 3)
        np.testing.assert_allclose(np.stack([client.tau[k * NS] for k in range(30)]),
                                   arm_log["replay"].tau_ext[:30], atol=1e-9)  # fmt: skip
        assert client.diag[-1].status[0].name == "/arm_observer: joint_states"
    finally:
        if client is not None:
            client.close()
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode == 0, out
    assert "FO on arm7" in out
