"""ROS 2 bags in (commands) and out (runs as MCAP): icmplan.bag."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from icmplan.bag import is_bag, read_twists, write_run_mcap
from icmplan.cli import main
from icmplan.controllers import make_controller
from icmplan.errors import InputError
from icmplan.platform import Platform, Wheel
from icmplan.runfile import load_run
from icmplan.scenario import load_scenario
from icmplan.sim import simulate

rosbags = pytest.importorskip("rosbags")
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SLALOM = str(ROOT / "problems" / "slalom.toml")

TS = get_typestore(Stores.ROS2_HUMBLE)
T0 = 1_700_000_000_123_456_789  # an epoch stamp, ns
# Irregular times, ns after T0, with a gap (0.503 s -> 1.771 s) longer than the 0.5 s timeout.
OFFSETS = (0, 33_000_000, 107_000_000, 121_000_000, 503_000_000, 1_771_000_000, 1_802_000_000)
VALUES = (
    (0.10, 0.00, 0.00),
    (0.20, 0.05, 0.10),
    (0.30, -0.05, 0.20),
    (0.31, 0.00, -0.30),
    (0.40, 0.10, 0.00),
    (0.25, 0.00, 0.50),
    (0.00, 0.00, 0.00),
)


def _twist(vx: float, vy: float, w: float) -> object:
    v3 = TS.types["geometry_msgs/msg/Vector3"]
    return TS.types["geometry_msgs/msg/Twist"](linear=v3(x=vx, y=vy, z=0.0), angular=v3(0, 0, w))


def _write_bag(
    path: Path,
    storage: str = "sqlite3",
    *,
    stamped: bool = False,
    topic: str = "/cmd_vel",
    offsets=OFFSETS,
    values=VALUES,
    jitter_ns: int = 0,
    extra: bool = True,
) -> Path:
    """A rosbag2 folder written by rosbags (not by icmplan): twists plus unrelated topics."""
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as w:
        mt = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
        c = w.add_connection(topic, mt, typestore=TS)
        if extra:
            other = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS)
            w.add_connection("/teleop/cmd_vel", "geometry_msgs/msg/Twist", typestore=TS)
            w.add_connection("/empty_cmd", "geometry_msgs/msg/Twist", typestore=TS)
            w.write(
                other, T0, TS.serialize_cdr(TS.types["std_msgs/msg/String"]("hi"), other.msgtype)
            )
        for k, (off, val) in enumerate(zip(offsets, values, strict=True)):
            msg = _twist(*val)
            stamp = T0 + off
            if stamped:  # the header stamp is the time; the bag receives it a little later
                sec, nsec = divmod(stamp, 1_000_000_000)
                hdr = TS.types["std_msgs/msg/Header"](
                    stamp=TS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id="base_link",
                )
                msg = TS.types["geometry_msgs/msg/TwistStamped"](header=hdr, twist=msg)
                stamp += jitter_ns * (1 + k % 3)
            w.write(c, stamp, TS.serialize_cdr(msg, mt))
    return path


def _reference(t: np.ndarray, timeout: float) -> np.ndarray:
    """Hold the latest message; zero once ``timeout`` s passed without one (written directly)."""
    times = np.array(OFFSETS) / 1e9
    out = np.zeros((t.size, 3))
    for k, tk in enumerate(t):
        latest = [i for i, ti in enumerate(times) if ti <= tk]
        if latest and tk - times[latest[-1]] < timeout:
            out[k] = VALUES[latest[-1]]
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("stamped", [False, True])
def test_bag_commands_held_and_zeroed_after_timeout(tmp_path, storage, stamped):
    bag = _write_bag(tmp_path / "bag", storage, stamped=stamped, jitter_ns=4_000_000)
    assert is_bag(bag)
    sc = load_scenario(bag)
    assert sc.duration == pytest.approx(1.802 + 0.5)
    t, cmd = sc.sample(0.02)
    np.testing.assert_array_equal(cmd, _reference(t, 0.5))
    # The gap is longer than the timeout: zero inside it, and the command back after it.
    assert np.all(cmd[(t >= 1.003 + 1e-9) & (t < 1.771)] == 0)
    assert np.all(cmd[(t > 0.6) & (t < 1.0)] == VALUES[4])
    # A longer timeout bridges the gap.
    t2, cmd2 = load_scenario(bag, cmd_timeout=2.0).sample(0.02)
    np.testing.assert_array_equal(cmd2, _reference(t2, 2.0))
    assert "header stamps" in sc.description if stamped else "receive times" in sc.description


def test_stamped_uses_header_stamp_not_receive_time(tmp_path):
    bag = _write_bag(tmp_path / "bag", stamped=True, jitter_ns=7_000_000)
    ns, _, msgtype = read_twists(bag)
    assert msgtype == "geometry_msgs/msg/TwistStamped"
    np.testing.assert_array_equal(ns, T0 + np.array(OFFSETS))


def test_single_mcap_file_and_db3_file(tmp_path):
    bag = _write_bag(tmp_path / "bag", "mcap")
    (mcap,) = bag.glob("*.mcap")
    single = tmp_path / "alone.mcap"
    mcap.rename(single)
    a = load_scenario(single).sample(0.02)[1]
    np.testing.assert_array_equal(a, _reference(np.arange(a.shape[0]) * 0.02, 0.5))
    bag2 = _write_bag(tmp_path / "bag2", "sqlite3")
    (db3,) = bag2.glob("*.db3")
    np.testing.assert_array_equal(load_scenario(db3).sample(0.02)[1], a)


def test_topic_option_and_other_topic(tmp_path):
    bag = _write_bag(tmp_path / "bag", topic="/base/twist", extra=False)
    with pytest.raises(InputError, match=r"no topic '/cmd_vel'.*twist topics: /base/twist"):
        load_scenario(bag)
    assert load_scenario(bag, topic="/base/twist").duration == pytest.approx(2.302)


@pytest.mark.parametrize(
    ("make", "kw", "match"),
    [
        (lambda p: _write_bag(p), {"topic": "/nope"}, r"twist topics: /cmd_vel, /empty_cmd, /tel"),
        (lambda p: _write_bag(p), {"topic": "/chatter"}, "has type std_msgs/msg/String, not"),
        (lambda p: _write_bag(p), {"topic": "/empty_cmd"}, "has no messages"),
        (lambda p: _write_bag(p), {"cmd_timeout": 0.0}, "--cmd-timeout must be a positive"),
        (lambda p: _write_bag(p), {"cmd_timeout": math.inf}, "--cmd-timeout must be a positive"),
        (lambda p: _garbage(p, b"not a bag at all" * 10), {}, "not a readable ROS 2 bag"),
        (lambda p: _truncated(p), {}, "ROS 2 bag"),
        (lambda p: _nan_bag(p), {}, "NaN or infinite twist"),
    ],
)
def test_bad_bags_one_line_exit_2_nothing_written(tmp_path, capsys, make, kw, match):
    bag = make(tmp_path / "bag")
    with pytest.raises(InputError, match=match):
        load_scenario(bag, **kw)
    out = tmp_path / "run.npz"
    argv = ["sim", str(bag), "--controller", "raw", "--out", str(out)]
    if "topic" in kw:
        argv += ["--topic", kw["topic"]]
    if "cmd_timeout" in kw:
        argv += ["--cmd-timeout", str(kw["cmd_timeout"])]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("icmplan: error:") and "\n" not in err
    assert not out.exists()


def _garbage(path: Path, data: bytes) -> Path:
    p = path.with_suffix(".mcap")
    p.write_bytes(data)
    return p


def _truncated(path: Path) -> Path:
    bag = _write_bag(path, "mcap")
    (mcap,) = bag.glob("*.mcap")
    data = mcap.read_bytes()
    return _garbage(path.parent / "cut", data[: len(data) // 2])


def _nan_bag(path: Path) -> Path:
    return _write_bag(path, values=(*VALUES[:-1], (math.nan, 0.0, 0.0)))


def test_topic_flags_rejected_for_non_bags(capsys):
    assert main(["sim", SLALOM, "--controller", "raw", "--topic", "/x"]) == 2
    assert "apply to ROS 2 bags only" in capsys.readouterr().err


def test_cli_sim_and_compare_on_a_bag(tmp_path, capsys):
    bag = _write_bag(tmp_path / "bag", "mcap", stamped=True, topic="/nav/cmd_vel")
    out = tmp_path / "run.npz"
    argv = ["sim", str(bag), "--topic", "/nav/cmd_vel", "--cmd-timeout", "0.3"]
    assert main([*argv, "--controller", "pid", "--out", str(out)]) == 0
    run = load_run(out)
    assert run.n == round((1.802 + 0.3) / 0.02)
    np.testing.assert_allclose(run.cmd, _reference(run.t, 0.3), atol=0)
    cmp_out = tmp_path / "cmp"
    argv = ["compare", str(bag), "--topic", "/nav/cmd_vel", "--controllers", "raw,pid,cob"]
    assert main([*argv, "--out", str(cmp_out)]) == 0
    assert any(cmp_out.iterdir())
    capsys.readouterr()


# ------------------------------------------------------------------------------- MCAP out
def _run(platform: Platform, controller: str = "pid", seconds: float = 2.0):
    sc = load_scenario(SLALOM)
    _, cmd = sc.sample(platform.dt)
    n = round(seconds / platform.dt)
    return simulate(
        platform,
        cmd[:n],
        make_controller(controller, platform),
        scenario="slalom",
        initial_steer=platform.rest_steer,
    )


TOPICS = {
    "/icmplan/meta": "std_msgs/msg/String",
    "/cmd_vel": "geometry_msgs/msg/TwistStamped",
    "/icmplan/wheel_setpoints": "sensor_msgs/msg/JointState",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/icmplan/markers": "visualization_msgs/msg/MarkerArray",
    "/icmplan/slip": "std_msgs/msg/Float64",
    "/icmplan/mode": "std_msgs/msg/Int32",
    "/icmplan/run": "std_msgs/msg/Float64MultiArray",
}


def test_npz_to_mcap_round_trip_and_mcap_reader(tmp_path):
    platform = Platform.care_o_bot_4()
    run = _run(platform)
    npz = tmp_path / "run.npz"
    run.save(npz)
    mcap_path = tmp_path / "run.mcap"
    stamp = 1_700_000_000.25
    assert main(["export", str(npz), "--out", str(mcap_path), "--stamp", str(stamp)]) == 0
    back = load_run(mcap_path)
    src = load_run(npz)
    assert set(back.arrays()) == set(src.arrays())
    for key, a in src.arrays().items():
        b = back.arrays()[key]
        assert b.shape == a.shape and b.dtype == a.dtype, key
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12, err_msg=key)
    assert back.meta == src.meta
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left

    make_reader = pytest.importorskip("mcap.reader").make_reader
    with mcap_path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {s.id: s for s in summary.schemas.values()}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    counts = summary.statistics.channel_message_counts
    for topic, typename in TOPICS.items():
        ch = channels[topic]
        assert ch.message_encoding == "cdr"
        schema = schemas[ch.schema_id]
        assert schema.name == typename and schema.encoding == "ros2msg" and schema.data
        assert counts[ch.id] == (1 if topic == "/icmplan/meta" else run.n), topic
    assert summary.statistics.message_start_time == round(stamp * 1e9)

    # The standard topics say what the run says (read back with rosbags).
    steer_names, drive_names = platform.joint_names
    with AnyReader([mcap_path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        got: dict[str, list] = {t: [] for t in TOPICS}
        for conn, t_ns, raw in reader.messages():
            got[conn.topic].append((t_ns, reader.deserialize(raw, conn.msgtype)))
    stamps = np.array([t for t, _ in got["/odom"]])
    np.testing.assert_array_equal(stamps, round(stamp * 1e9) + np.round(run.t * 1e9))
    odom = got["/odom"]
    np.testing.assert_allclose(
        [(m.pose.pose.position.x, m.pose.pose.position.y) for _, m in odom], run.pose[:, :2]
    )
    heading = [
        2 * math.atan2(m.pose.pose.orientation.z, m.pose.pose.orientation.w) for _, m in odom
    ]
    np.testing.assert_allclose(np.unwrap(heading), run.pose[:, 2], atol=1e-12)
    np.testing.assert_allclose([m.twist.twist.angular.z for _, m in odom], run.twist[:, 2])
    np.testing.assert_allclose(
        [(m.twist.linear.x, m.twist.linear.y, m.twist.angular.z) for _, m in got["/cmd_vel"]],
        run.cmd,
    )
    js = got["/joint_states"][5][1]
    assert list(js.name) == [*steer_names, *drive_names]
    np.testing.assert_allclose(js.position[:3], run.steer_actual[5])  # steer_zero = 0 here
    assert js.header.stamp.sec == int((round(stamp * 1e9) + round(run.t[5] * 1e9)) // 10**9)
    sp = got["/icmplan/wheel_setpoints"][7][1]
    np.testing.assert_allclose(sp.velocity[:3], run.steer_rate[7])
    np.testing.assert_allclose(
        sp.velocity[3:], run.wheel_speed[7] / platform.radii
    )  # kappa = d = 0
    assert [m.data for _, m in got["/icmplan/mode"]] == run.mode.tolist()
    np.testing.assert_array_equal([m.data for _, m in got["/icmplan/slip"]], run.slip)
    tf = got["/tf"][3][1].transforms[0]
    assert tf.header.frame_id == "odom" and tf.child_frame_id == "base_link"
    marks = got["/icmplan/markers"][50][1].markers
    assert [mk.ns for mk in marks] == ["icm", "wheel_axes"] and len(marks[1].points) == 6
    head = json.loads(got["/icmplan/meta"][0][1].data)
    assert head["meta"]["platform"]["name"] == "care-o-bot-4"
    assert conns["/icmplan/meta"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"


def test_axle_lines_meet_at_the_icm(tmp_path):
    platform = Platform.care_o_bot_3()
    cmd = np.tile([0.3, 0.1, 0.5], (50, 1))  # ICM at (-0.2, 0.6) m
    run = simulate(platform, cmd, make_controller("spherical", platform), scenario="turn")
    path = tmp_path / "r.mcap"
    write_run_mcap(run, path)
    with AnyReader([path]) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/icmplan/markers"]
        msgs = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages([conn])]
    drawn = 0
    for k, msg in enumerate(msgs):
        icm, axes = msg.markers
        if icm.action != 0:
            continue
        drawn += 1
        ends = [(p.x, p.y) for p in axes.points[1::2]]
        np.testing.assert_allclose(ends, [(icm.pose.position.x, icm.pose.position.y)] * 4)
        # Each axle line starts at its wheel's contact point and runs across the wheel.
        s = run.steer_actual[k]
        start = np.array([(p.x, p.y) for p in axes.points[0::2]])
        d = np.asarray(ends) - start
        rolling = np.stack([np.cos(s), np.sin(s)], axis=1)
        np.testing.assert_allclose(np.sum(d * rolling, axis=1), 0.0, atol=1e-9)
    assert drawn > 10


def test_sim_out_mcap_and_steering_zero_in_joint_positions(tmp_path):
    # A platform whose back wheels' joints read s − pi (frames turned in its description).
    base = Platform.care_o_bot_3()
    wheels = tuple(
        Wheel(w.name, w.x, w.y, w.radius, w.offset, w.coupling, steer_zero=math.pi * (w.x < 0))
        for w in base.wheels
    )
    plat = Platform("turned", wheels, base.limits)
    toml = tmp_path / "turned.toml"
    toml.write_text(plat.to_toml())
    out = tmp_path / "run.mcap"
    argv = ["sim", SLALOM, "--controller", "raw", "--platform", str(toml)]
    assert main([*argv, "--out", str(out), "--stamp", "now"]) == 0
    run = load_run(out)
    with AnyReader([out]) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/icmplan/wheel_setpoints"]
        msgs = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages([conn])]
    pos = np.array([m.position[:4] for m in msgs])
    np.testing.assert_allclose(pos, run.steer - plat.steer_zeros, atol=1e-12)
    assert list(msgs[0].name[:2]) == ["fl_steer_joint", "bl_steer_joint"]


def test_write_failures_keep_the_old_file(tmp_path):
    run = _run(Platform.care_o_bot_3(), "raw", 0.2)
    target = tmp_path / "old.mcap"
    target.write_bytes(b"old")
    bare = type(run)(**{**run.arrays(), "meta": {}})
    with pytest.raises(InputError, match="no 'platform'"):
        write_run_mcap(bare, target)
    with pytest.raises(InputError, match="--stamp"):
        write_run_mcap(run, target, stamp=math.nan)
    with pytest.raises(InputError, match="4 wheels"):
        write_run_mcap(run, target, platform=Platform.care_o_bot_4())
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap"]
    with pytest.raises(InputError, match="not an icmplan run"):
        load_run(_write_bag(tmp_path / "b", "mcap").glob("*.mcap").__next__())
    assert main(["export", str(target), "--out", str(tmp_path / "x.npz")]) == 2


def test_fast_decoder_agrees_with_rosbags():
    from icmplan.bag import _decode_twist

    rng = np.random.default_rng(3)
    for k in range(12):
        tw = _twist(*rng.normal(size=3))
        raw = TS.serialize_cdr(tw, "geometry_msgs/msg/Twist")
        assert _decode_twist(raw, False) == (0, tw.linear.x, tw.linear.y, tw.angular.z)
        hdr = TS.types["std_msgs/msg/Header"](
            stamp=TS.types["builtin_interfaces/msg/Time"](sec=1_700_000_000 + k, nanosec=k * 7),
            frame_id="b" * k,  # every string length: the twist's 8-byte alignment moves
        )
        st = TS.types["geometry_msgs/msg/TwistStamped"](header=hdr, twist=tw)
        raw = TS.serialize_cdr(st, "geometry_msgs/msg/TwistStamped")
        want = ((1_700_000_000 + k) * 10**9 + k * 7, tw.linear.x, tw.linear.y, tw.angular.z)
        assert _decode_twist(raw, True) == want
        be = TS.serialize_cdr(st, "geometry_msgs/msg/TwistStamped", little_endian=False)
        assert _decode_twist(be, True) is None  # big-endian CDR: rosbags decodes it


def test_big_endian_bag_is_read_too(tmp_path):
    bag = tmp_path / "be"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=TS)
        for k, val in enumerate(VALUES):
            raw = TS.serialize_cdr(_twist(*val), c.msgtype, little_endian=False)
            w.write(c, T0 + OFFSETS[k], raw)
    t, cmd = load_scenario(bag).sample(0.02)
    np.testing.assert_array_equal(cmd, _reference(t, 0.5))


_QUICK = ("--minutes", "0.05", "--repeats", "1", "--export")


def test_bench_script_runs(tmp_path):
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run(
        [sys.executable, str(root / "scripts" / "bench_bag.py"), *_QUICK],
        capture_output=True,
        text=True,
        cwd=root,
        env=dict(os.environ, MPLBACKEND="Agg"),
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert "median" in r.stdout and "export" in r.stdout


def test_missing_rosbags_names_the_extra(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    bag = _write_bag(tmp_path / "bag")
    with pytest.raises(InputError, match=r"pip install 'icmplan\[ros\]'"):
        load_scenario(bag)
    out = tmp_path / "run.mcap"
    assert main(["sim", SLALOM, "--controller", "raw", "--out", str(out)]) == 2
    assert "icmplan[ros]" in capsys.readouterr().err and not out.exists()


def test_cli_plan_on_a_bag_writes_mcap(tmp_path, capsys):
    bag = _write_bag(tmp_path / "bag", "sqlite3", stamped=True)
    out = tmp_path / "plan.mcap"
    assert main(["plan", str(bag), "--cmd-timeout", "0.4", "--out", str(out)]) == 0
    plan = load_run(out)  # an MCAP file, not an NPZ under that name
    assert plan.n == round((1.802 + 0.4) / 0.02) and plan.controller == "plan"
    capsys.readouterr()


@pytest.mark.parametrize("stamp", ["nan", "-1", "yesterday"])
def test_bad_stamp_is_refused_before_the_run(tmp_path, capsys, stamp):
    out = tmp_path / "run.mcap"
    with pytest.raises(SystemExit) as exc:
        main(["sim", SLALOM, "--controller", "raw", "--out", str(out), "--stamp", stamp])
    assert exc.value.code == 2 and not out.exists()
    assert "--stamp" in capsys.readouterr().err
