#!/usr/bin/env python3
"""A second, independent simulated lab, written apart from emcal-sim, so that the fit is also
judged on logs it was not designed around.

It shares nothing with emcal's simulator but the public contract (interfaces.md): its own rig
(random F_A, F_B), its own EM volume (a 280 x 240 x 200 mm box around z = -280 mm), its own
distortion (a gradient, a quadratic term and Gaussian bumps in position and rotation), its own
trajectories (static poses joined by smooth 0.5 s moves for registration; Lissajous sweeps with
rotation for calibration and validation), its own rates, transport delays and timestamp jitter,
other handles (EM 0B, reference 03), repeated frames from a fast poller, and the Python `mcap`
writer.

  other_lab.py simulate OUT_DIR [--seed N] [--latency-ms X] [--ref-hz F] [--scale S]
                       [--drift] [--arrival] [--fast] [--metal T,X,Y,Z,MM] [--orient MM]
                       [--five-dof] [--sensors N]
  other_lab.py score LOG.mcap     # corrected vs true poses after rigid alignment, as JSON

`simulate` writes registration.mcap, calibration.mcap, validation.mcap (each with /truth/aurora)
and truth.json (`latency_ms`: the effective latency the contract defines, transport delays
included; `noise_floor_mm`, `noise_floor_deg`: the mean error that the EM noise alone leaves;
`noise_floor_axis_deg`: the same for the sensor axis alone; `sensors`: handle, kind and F_B of every
EM sensor; `orient_change_mm`, `orient_change_deg`: the mean change of the error as the axis turns
from -35 to +35 degrees, 0 without --orient).

Issue 9 (errors that depend on where the sensor points, 5DOF sensors, several sensors on one body):
  --orient MM   near-metal errors that depend on the sensor axis a = R z: two "plates" (a unit
                normal n, a centre, a Gaussian reach w) add g(p) (alpha (a.n) n + beta n x a) to the
                position error and g(p) gamma n x a to the rotation error, g = exp(-|p-c|^2 / 2w^2),
                scaled so that tilting the axis from -35 to +35 degrees about a random horizontal
                line changes the position error by MM on average over the box (and the rotation
                error by 0.3 * MM degrees). Calibration sweeps then rotate +-35 degrees, validation
                +-30 (40 otherwise).
  --five-dof    the EM sensors are 5DOF: the device reports the measured axis, and a roll of its own
                making (the frame whose x axis is nearest a helper direction turning at 3 degrees/s),
                with indicator value 0; /truth/aurora keeps the true pose. A coil senses no roll, so
                the distortion deflects its axis in the lab frame (a -> a + r x a, normalised), a
                function of the true position and axis only (6DOF sensors: R exp(r), their frame).
  --sensors N   N sensors (1-3) on the one body, handles 0B, 0C, 0D: each further sensor's axis is
                tilted 55-70 degrees from the first's (azimuths about 120 degrees apart), 25-45 mm away.
`score` also gives `axis_deg` (the sensor axis alone, after the alignment and the constant rotation)
and `axis_raw_deg` (after the alignment only: the figure for 5DOF sensors).
"""
import argparse
import json
import math

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

EM_NOISE_MM, EM_NOISE_DEG = 0.08, 0.03
REF_NOISE_MM, REF_NOISE_DEG = 0.03, 0.01
EM_DELAY_S, EM_DELAY_JITTER_S = 0.004, 0.001      # + |N(0,1)| * jitter
REF_DELAY_S, REF_DELAY_JITTER_S = 0.002, 0.0005
HALF_NORMAL_MEAN = math.sqrt(2 / math.pi)
CENTER = np.array([10.0, -20.0, -280.0])
HALF = np.array([140.0, 120.0, 100.0])


def exp_so3(r):
    th = np.linalg.norm(r)
    if th < 1e-15:
        return np.eye(3)
    k = r / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def log_so3(R):
    a = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    if a < 1e-12:
        return np.zeros(3)
    return a / (2 * math.sin(a)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def to_quat(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def from_quat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_rotation(rng, max_deg):
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    return exp_so3(v * math.radians(max_deg) * rng.uniform(0.3, 1.0))


class Lab:
    def __init__(self, seed, scale):
        rng = np.random.default_rng(seed)
        self.RA, self.tA = random_rotation(rng, 170), np.array([400.0, -150.0, 1800.0])
        self.RB, self.tB = random_rotation(rng, 120), np.array([30.0, -12.0, 55.0])
        self.G = rng.normal(size=(3, 3)) * 0.006
        self.bumps = [(CENTER + HALF * rng.uniform(-0.6, 0.6, 3), rng.normal(size=3), 60.0) for _ in range(3)]
        self.rbumps = [(CENTER + HALF * rng.uniform(-0.6, 0.6, 3), rng.normal(size=3) * 0.006, 70.0)
                       for _ in range(2)]
        self.k = scale / 3.0
        self.metal_dir = np.random.default_rng(seed + 99).normal(size=3)
        self.metal_dir /= np.linalg.norm(self.metal_dir)

    def distortion(self, p):
        d = p - CENTER
        e = self.G @ d + 1e-5 * np.array([d[0] * d[1], d[1] * d[2], d[0] ** 2])
        for c, a, s in self.bumps:
            e = e + a * math.exp(-np.sum((p - c) ** 2) / (2 * s * s))
        r = 0.0005 * (d / 100.0) ** 2
        for c, a, s in self.rbumps:
            r = r + a * math.exp(-np.sum((p - c) ** 2) / (2 * s * s))
        return self.k * e, self.k * r

    def metal(self, p, t, phase, spec):
        """A metal object of this lab's own form (--metal T,X,Y,Z,MM): from T seconds into the
        validation session, a Lorentzian-shaped pull along a direction drawn from the seed (MM mm at
        the object, half of it 40 mm away) and a matching twist."""
        if spec is None or phase != 2 or t < spec[0]:
            return np.zeros(3), np.zeros(3)
        d2 = float(np.sum((p - np.array(spec[1:4])) ** 2))
        w = spec[4] / (1.0 + d2 * (math.sqrt(2) - 1) / 40.0 ** 2) ** 2
        return w * self.metal_dir, w * 0.004 * self.metal_dir[::-1]


class AxisDistortion:
    """This lab's orientation-dependent distortion (--orient): see the module docs."""

    def __init__(self, seed, change_mm):
        rng = np.random.default_rng(seed + 9001)
        self.plates = []
        for _ in range(2):
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            c = CENTER + HALF * rng.uniform(-0.7, 0.7, 3)
            self.plates.append((n, c, rng.uniform(90.0, 140.0), rng.uniform(0.6, 1.4),
                                rng.uniform(-0.8, 0.8), rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)))
        self.ke, self.kr = 1.0, 1.0
        de, dr = self.change(np.random.default_rng(seed + 9002), 2000)
        self.ke = change_mm / de if de > 0 else 0.0
        self.kr = math.radians(0.3 * change_mm) / dr if dr > 0 else 0.0

    def eval(self, p, a):
        e, r = np.zeros(3), np.zeros(3)
        for n, c, w, alpha, beta, gamma in self.plates:
            g = math.exp(-np.sum((p - c) ** 2) / (2 * w * w))
            e = e + g * (alpha * (a @ n) * n + beta * np.cross(n, a))
            r = r + g * gamma * np.cross(n, a)
        return self.ke * e, self.kr * r

    def change(self, rng, count):
        """Mean |error(+35 deg) - error(-35 deg)| (mm, rad) for axes tilted about random horizontal lines."""
        de = dr = 0.0
        for _ in range(count):
            p = CENTER + HALF * rng.uniform(-1, 1, 3)
            phi = rng.uniform(0, 2 * math.pi)
            s, c = math.sin(math.radians(35)), math.cos(math.radians(35))
            e1, r1 = self.eval(p, np.array([s * math.cos(phi), s * math.sin(phi), c]))
            e2, r2 = self.eval(p, np.array([-s * math.cos(phi), -s * math.sin(phi), c]))
            de += np.linalg.norm(e1 - e2)
            dr += np.linalg.norm(r1 - r2)
        return de / count, dr / count


def body_sensors(seed, count, RB, tB):
    """Each sensor's pose relative to the first, (R_k, t_k), and its F_B (sensor -> body)."""
    rng = np.random.default_rng(seed + 31337)
    out = [(np.eye(3), np.zeros(3))]
    for k in range(1, count):
        az = math.radians(120.0 * (k - 1) + rng.uniform(-20, 20))
        tilt = math.radians(rng.uniform(55, 70))
        d = rng.normal(size=3)
        out.append((exp_so3(np.array([math.cos(az), math.sin(az), 0.0]) * tilt),
                    d / np.linalg.norm(d) * rng.uniform(25, 45)))
    f_b = [(RB @ R, RB @ t + tB) for R, t in out]
    return out, f_b


def coil_deflected(R, r):
    """A 5DOF coil's distorted orientation: it senses no roll, so this lab deflects its axis a in the
    lab frame, to the direction of a + r x a (r the distortion's rotation vector at the true pose),
    by the smallest turn: the measured axis is a function of the true position and axis alone."""
    a = R[:, 2]
    b = a + np.cross(r, a)
    b /= np.linalg.norm(b)
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    if s < 1e-15:
        return R
    return exp_so3(c / s * math.atan2(s, a @ b)) @ R


def five_dof_report(Rm, t, k):
    """A 5DOF report: the measured axis, and the roll nearest a helper direction turning at 3 deg/s."""
    a = Rm[:, 2]
    w = math.radians(3.0) * t + 2.0 * k
    h = np.array([math.cos(w), math.sin(w), 0.3])
    x = h - (h @ a) * a
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0]) - a[0] * a
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(a, x), a])


def static_pose(k):
    r = np.random.default_rng(1000 + k)
    return random_rotation(r, 40), CENTER + HALF * r.uniform(-0.8, 0.8, 3)


def pose_at(t, phase, static, rot_deg=40.0):
    if static:  # a pose held for 1.5 s, then a smooth 0.5 s move to the next
        k = int(t // 2.0)
        R0, p0 = static_pose(k)
        u = (t - 2.0 * k - 1.5) / 0.5
        if u <= 0:
            return R0, p0
        R1, p1 = static_pose(k + 1)
        u = u * u * (3 - 2 * u)
        return R0 @ exp_so3(u * log_so3(R0.T @ R1)), p0 + u * (p1 - p0)
    f = np.array([0.071, 0.053, 0.089]) * (1 + 0.1 * phase)
    p = CENTER + 0.92 * HALF * np.sin(2 * math.pi * f * t + np.array([0.3, 1.1, 2.0]) * (phase + 1))
    rv = np.radians(rot_deg) * np.sin(2 * math.pi * np.array([0.11, 0.07, 0.13]) * t + phase)
    return exp_so3(rv), p


# --- Device clocks, a loaded host and fast robot moves (issue 8), this lab's own models ---------
# --drift: the EM clock runs 45 ppm fast, the reference's 15 ppm slow (frame instants follow them).
# --arrival: host arrival delays from their own random stream (the same poses with or without it):
#   a two-state burst chain per device (enter 4 %, stay 75 %: ~14 % of frames in bursts, each
#   1 ms + Gamma(2, 2 ms) late), host stalls starting on 0.1 % of frames for 20 + 40·Beta(2, 2) ms
#   holding everything that arrives until they end, and a 0.15 ms queue so order is kept.
# --fast: calibration and validation become point-to-point moves, 0.25 s half-cosine blends
#   (peak acceleration π²/2 · d / T²) between random points held 0.35 s.
DRIFT_PPM = {"em": 45.0, "ref": -15.0}
FAST_HOLD_S, FAST_MOVE_S = 0.35, 0.25


def arrival_delays(lts, rng):
    out, burst, stall_end, last = [], False, -1, -1
    for lt in lts:
        burst = rng.uniform() < (0.75 if burst else 0.04)
        a = lt + (int((1e-3 + rng.gamma(2.0, 2e-3)) * 1e9) if burst else 0)
        if rng.uniform() < 0.001:
            stall_end = a + int((0.020 + 0.040 * rng.beta(2, 2)) * 1e9)
        if a < stall_end:
            a = stall_end
        if last >= 0:
            a = max(a, last + 150_000)
        out.append(a)
        last = a
    return out


def fast_point(k, phase):
    r = np.random.default_rng(77_000 + 1000 * phase + k)
    return random_rotation(r, 25), CENTER + HALF * r.uniform(-0.85, 0.85, 3)


def fast_pose_at(t, phase):
    cycle = FAST_HOLD_S + FAST_MOVE_S
    k = int(t // cycle)
    R0, p0 = fast_point(k, phase)
    u = (t - cycle * k - FAST_HOLD_S) / FAST_MOVE_S
    if u <= 0:
        return R0, p0
    R1, p1 = fast_point(k + 1, phase)
    u = 0.5 - 0.5 * math.cos(math.pi * u)
    return R0 @ exp_so3(u * log_so3(R0.T @ R1)), p0 + u * (p1 - p0)


def message(handle, R, p, frame, rms=0.1, more=()):
    """One reply: the tool `handle`, then `more` tools as (handle, R, p, rms), same frame."""
    tools = [{"handle": h, "status": "ok", "q": [float(v) for v in to_quat(Rk)],
              "t": [float(v) for v in pk], "rms": r, "port_status": 49, "frame": frame,
              "out_of_volume": False, "partially_out_of_volume": False}
             for h, Rk, pk, r in [(handle, R, p, rms), *more]]
    return json.dumps({"tools": tools}).encode()


EM_HANDLES = ["0B", "0C", "0D"]


def simulate(args):
    lab = Lab(args.seed, args.scale)
    axis_field = AxisDistortion(args.seed, args.orient) if args.orient > 0 else None
    rel, f_bs = body_sensors(args.seed, args.sensors, lab.RB, lab.tB)
    rot = {0: 40.0, 1: 35.0, 2: 30.0} if axis_field else {0: 40.0, 1: 40.0, 2: 40.0}
    em_rms = 0.0 if args.five_dof else 0.1
    rng = np.random.default_rng(args.seed + 1)
    latency_s = args.latency_ms / 1000.0
    t0 = 1.7e9
    schema = json.dumps({"type": "object", "title": "emcal.TrackerFrame"}).encode()
    for name, duration, phase, static in [("registration", 60, 0, True), ("calibration", 150, 1, False),
                                          ("validation", 60, 2, False)]:
        messages, em_rows, ref_rows = [], [], []
        em_fast = 1 + 1e-6 * DRIFT_PPM["em"] * args.drift  # exactly 1 without --drift
        ref_fast = 1 + 1e-6 * DRIFT_PPM["ref"] * args.drift
        fast = args.fast and not static
        for i in range(int(duration * args.em_hz)):
            t = i / args.em_hz / em_fast + rng.normal() * 0.0005
            R1, p1 = fast_pose_at(t, phase) if fast else pose_at(t, phase, static, rot[phase])
            meas, true = [], []
            for k, (Dr, Dt) in enumerate(rel):
                R, p = R1 @ Dr, p1 + R1 @ Dt
                e, r = lab.distortion(p)
                e_m, r_m = lab.metal(p, t, phase, args.metal)
                e, r = e + e_m, r + r_m
                if axis_field:
                    de, dr = axis_field.eval(p, R[:, 2])
                    e, r = e + de, r + dr
                noise = math.radians(EM_NOISE_DEG) * rng.normal(size=3)
                if args.five_dof:
                    Rm = five_dof_report(coil_deflected(R, r) @ exp_so3(noise), t, k)
                else:
                    Rm = R @ exp_so3(r + noise)
                pm = p + e + EM_NOISE_MM * rng.normal(size=3)
                meas.append((EM_HANDLES[k], Rm, pm, em_rms))
                true.append((EM_HANDLES[k], R, p, 0.1))
            lt = int((t0 + t + latency_s + EM_DELAY_S + abs(rng.normal()) * EM_DELAY_JITTER_S) * 1e9)
            raw = message(*meas[0][:3], 5000 + i, em_rms, meas[1:])
            row = [(0, "/aurora/frames", raw),
                   (0, "/truth/aurora", message(*true[0][:3], 5000 + i, 0.1, true[1:]))]
            if rng.uniform() < 0.05:  # a fast poller reads the same frame again
                row.append((2_000_000, "/aurora/frames", raw))
            em_rows.append((lt, row))
        for j in range(int(duration * args.ref_hz)):
            t = j / args.ref_hz / ref_fast + 0.0031
            R, p = fast_pose_at(t, phase) if fast else pose_at(t, phase, static, rot[phase])
            Rot = lab.RA @ R @ lab.RB.T
            pot = lab.RA @ p + lab.tA - Rot @ lab.tB
            Rot = Rot @ exp_so3(math.radians(REF_NOISE_DEG) * rng.normal(size=3))
            pot = pot + REF_NOISE_MM * rng.normal(size=3)
            lt = int((t0 + t + REF_DELAY_S + abs(rng.normal()) * REF_DELAY_JITTER_S) * 1e9)
            ref_rows.append((lt, [(0, "/reference/frames", message("03", Rot, pot, 90 + j))]))
        late = np.random.default_rng(args.seed + 4242 + phase)
        for rows in (em_rows, ref_rows):
            lts = [lt for lt, _ in rows]
            if args.arrival:
                lts = arrival_delays(lts, late)
            messages.extend((lt + dt, topic, data) for lt, (_, row) in zip(lts, rows) for dt, topic, data in row)
        messages.sort(key=lambda m: m[0])
        with open(f"{args.out}/{name}.mcap", "wb") as f:
            w = Writer(f)
            w.start()
            sid = w.register_schema(name="emcal.TrackerFrame", encoding="jsonschema", data=schema)
            channels = {t: w.register_channel(topic=t, message_encoding="json", schema_id=sid)
                        for t in ["/aurora/frames", "/reference/frames", "/truth/aurora"]}
            for k, (lt, topic, data) in enumerate(messages):
                w.add_message(channel_id=channels[topic], log_time=lt, publish_time=lt, data=data, sequence=k)
            w.finish()
    effective = args.latency_ms + 1000 * (EM_DELAY_S + EM_DELAY_JITTER_S * HALF_NORMAL_MEAN
                                          - REF_DELAY_S - REF_DELAY_JITTER_S * HALF_NORMAL_MEAN)
    chi3_mean = math.sqrt(8 / math.pi)  # mean norm of a 3-vector of unit normals
    truth = {"latency_ms": effective, "em_hz": args.em_hz, "ref_hz": args.ref_hz, "scale": args.scale,
             "seed": args.seed, "noise_floor_mm": EM_NOISE_MM * chi3_mean,
             "noise_floor_deg": EM_NOISE_DEG * chi3_mean,
             # the axis moves with two of the three rotation noise components: a Rayleigh mean
             "noise_floor_axis_deg": EM_NOISE_DEG * math.sqrt(math.pi / 2),
             "sensors": [{"handle": EM_HANDLES[k], "kind": "5dof" if args.five_dof else "6dof",
                          "f_b": {"q": [float(v) for v in to_quat(Rb)], "t": [float(v) for v in tb]}}
                         for k, (Rb, tb) in enumerate(f_bs)],
             "orient_change_mm": 0.0, "orient_change_deg": 0.0}
    if axis_field:
        de, dr = axis_field.change(np.random.default_rng(args.seed + 9003), 2000)
        truth["orient_change_mm"], truth["orient_change_deg"] = float(de), math.degrees(dr)
    with open(f"{args.out}/truth.json", "w") as f:
        json.dump(truth, f, indent=1)
    print(json.dumps(truth))


def kabsch(P, Q):
    pc, qc = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, qc - R @ pc


def score(args):
    topics = ["/aurora/frames", "/aurora/corrected", "/truth/aurora"]
    data = {t: {} for t in topics}
    with open(args.log, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(topics=topics):
            for tool in json.loads(m.data)["tools"]:
                if tool["status"] == "ok":
                    data[channel.topic].setdefault((tool["handle"], tool["frame"]), tool)
    out = {}
    for topic, name in [("/aurora/frames", "original"), ("/aurora/corrected", "corrected")]:
        keys = [k for k in data["/truth/aurora"] if k in data[topic] and data[topic][k].get("corrected", True)]
        P = np.array([data[topic][k]["t"] for k in keys])
        Q = np.array([data["/truth/aurora"][k]["t"] for k in keys])
        R, t = kabsch(P, Q)
        pos = np.linalg.norm(P @ R.T + t - Q, axis=1)
        E = [from_quat(data["/truth/aurora"][k]["q"]).T @ R @ from_quat(data[topic][k]["q"]) for k in keys]
        C = exp_so3(np.mean([log_so3(e) for e in E], axis=0))
        ori = [math.degrees(np.linalg.norm(log_so3(e @ C.T))) for e in E]
        # The sensor axis alone, after the same alignment: `axis_deg` also removes the constant
        # rotation C (the 6DOF figure), `axis_raw_deg` does not (5DOF: with an arbitrary roll a
        # constant rotation in the sensor's frame means nothing, so compare the axes as reported).
        def axis_angle(k, offset):
            a = R @ from_quat(data[topic][k]["q"]) @ offset.T @ np.array([0.0, 0.0, 1.0])
            b = from_quat(data["/truth/aurora"][k]["q"])[:, 2]
            return math.degrees(math.acos(max(-1.0, min(1.0, a @ b))))
        ax = [axis_angle(k, C) for k in keys]
        ax_raw = [axis_angle(k, np.eye(3)) for k in keys]
        out[name] = {"frames": len(keys), "position_mm": float(pos.mean()), "orientation_deg": float(np.mean(ori)),
                     "axis_deg": float(np.mean(ax)),
                     "axis_raw_deg": float(np.mean(ax_raw)),
                     "alignment_deg": math.degrees(np.linalg.norm(log_so3(R))), "alignment_mm": float(np.linalg.norm(t))}
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("simulate")
    s.add_argument("out")
    s.add_argument("--seed", type=int, default=7)
    s.add_argument("--latency-ms", type=float, default=-37.0)
    s.add_argument("--em-hz", type=float, default=40.0)
    s.add_argument("--ref-hz", type=float, default=50.0)
    s.add_argument("--scale", type=float, default=3.0)
    s.add_argument("--drift", action="store_true", help="device clocks off their nominal rates")
    s.add_argument("--arrival", action="store_true", help="a loaded host: bursts, stalls, queueing")
    s.add_argument("--fast", action="store_true", help="fast point-to-point moves for calibration and validation")
    s.add_argument("--metal", type=lambda v: [float(x) for x in v.split(",")], default=None,
                   help="T,X,Y,Z,MM: a metal object at X,Y,Z (mm) from T s into the validation session")
    s.add_argument("--orient", type=float, default=0.0, metavar="MM",
                   help="errors that depend on the sensor axis: MM of change from -35 to +35 degrees")
    s.add_argument("--five-dof", action="store_true", help="5DOF sensors: the axis, an arbitrary roll, indicator 0")
    s.add_argument("--sensors", type=int, default=1, choices=[1, 2, 3], help="sensors on the one body")
    c = sub.add_parser("score")
    c.add_argument("log")
    args = ap.parse_args()
    simulate(args) if args.cmd == "simulate" else score(args)


if __name__ == "__main__":
    main()
