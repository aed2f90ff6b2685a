#!/usr/bin/env python3
"""A numpy peer of `emcal fit`: the yardstick for the fit's speed (issue 10).

Usage: fit_numpy.py CALIBRATION.mcap [--registration REGISTRATION.mcap] [--degree 4]
                    [--no-latency] [--em-tool HH] [--reference-tool HH]

What a competent lab script would do, vectorised with numpy, on the same logs:
1. parse both MCAP files (`mcap` reader, JSON messages), keep the first `ok` tool of each frame
   (first arrival of each frame number);
2. latency search (unless --no-latency): the registration residual at delays from -200 to +200 ms
   in 5 ms steps, then a golden-section refinement to 0.01 ms around the best;
3. registration (Wu & Taylor, the equations of emcal's method notes): Horn on the rotation axes of relative
   motions, three linearised least-squares rounds, Horn again for F_B;
4. the truth of every calibration frame, its error, and a tensor-product Bernstein fit of degree N
   by `numpy.linalg.lstsq` (six outputs, one design matrix).
Prints the time of each step and the fit's RMS residual; used by benches/fit_speed.sh. It is not
emcal's method to the letter (no robust weights, no cross-validation): it is the work a user would
compare with.
"""

import argparse
import json
import sys
import time
from math import comb

import numpy as np
from mcap.reader import make_reader


def read_log(path, em_tool, ref_tool):
    """(t_ns, q[w,x,y,z], p) arrays per topic for the chosen (or first ok) tool."""
    out = {"/aurora/frames": {}, "/reference/frames": {}}
    want = {"/aurora/frames": em_tool, "/reference/frames": ref_tool}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(out)):
            body = json.loads(message.data)
            for tool in body.get("tools", []):
                if tool.get("status") != "ok":
                    continue
                if tool.get("out_of_volume") or tool.get("partially_out_of_volume"):
                    continue
                if want[channel.topic] and tool["handle"] != want[channel.topic]:
                    continue
                key = tool.get("frame", message.log_time)
                out[channel.topic].setdefault(key, (message.log_time, tool["q"], tool["t"]))
                break
    result = {}
    for topic, frames in out.items():
        rows = sorted(frames.values())
        t = np.array([r[0] for r in rows], dtype=np.int64)
        q = np.array([r[1] for r in rows], dtype=float).reshape(-1, 4)
        p = np.array([r[2] for r in rows], dtype=float).reshape(-1, 3)
        result[topic] = (t, q / np.linalg.norm(q, axis=1, keepdims=True), p)
    return result["/aurora/frames"], result["/reference/frames"]


def qmul(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def qmat(q):
    """Rotation matrices of unit quaternions [w, x, y, z] (..., 3, 3)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def slerp(q0, q1, u):
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    s = np.where(small, 1.0, s)
    a = np.where(small, 1 - u, np.sin((1 - u) * theta) / s)
    b = np.where(small, u, np.sin(u * theta) / s)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate(ref, t, max_gap_ns=100_000_000):
    """Reference poses at times t (linear + SLERP); mask of the times that could be served."""
    rt, rq, rp = ref
    i = np.searchsorted(rt, t) - 1
    ok = (i >= 0) & (i + 1 < len(rt))
    i = np.clip(i, 0, len(rt) - 2)
    gap = rt[i + 1] - rt[i]
    ok &= gap <= max_gap_ns
    u = np.clip((t - rt[i]) / np.maximum(gap, 1), 0.0, 1.0)
    p = rp[i] + u[:, None] * (rp[i + 1] - rp[i])
    q = slerp(rq[i], rq[i + 1], u)
    return q, p, ok


def horn(src, dst, w=None):
    """R, t with dst ≈ R src + t (Horn's quaternion method, weights w)."""
    w = np.ones(len(src)) if w is None else w
    cs, cd = np.average(src, 0, w), np.average(dst, 0, w)
    s = (w[:, None, None] * (src - cs)[:, :, None] * (dst - cd)[:, None, :]).sum(0)
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = s
    n = np.array([[sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
                  [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
                  [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
                  [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz]])
    vals, vecs = np.linalg.eigh(n)
    r = qmat(vecs[:, -1])
    return r, cd - r @ cs


def axis_angle(r):
    """Unit axes and angles of rotation matrices (..., 3, 3)."""
    angle = np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12), angle


def skew(v):
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def expm(a):
    th = np.linalg.norm(a)
    if th < 1e-15:
        return np.eye(3)
    k = skew((a / th)[None])[0]
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def register(rm, pm, ro, po, rounds=3):
    """F_A (R, p) and F_B (R, p) from EM (rm, pm) and optical (ro, po) poses; the mean residual."""
    # Relative motions against the first frame: F_C = F_m F_m(0)^-1, F_D = F_OT F_OT(0)^-1.
    rc = rm @ rm[0].T
    pc = pm - np.einsum("kij,j->ki", rc, pm[0])
    rd = ro @ ro[0].T
    pd = po - np.einsum("kij,j->ki", rd, po[0])
    ac, jc = axis_angle(rc)
    ad, jd = axis_angle(rd)
    use = (jc > np.radians(2)) & (jd > np.radians(2))
    if use.sum() < 3:
        raise SystemExit("too little rotation for a registration")
    w = 1 / (1 + 10 * ((jd[use] - jc[use]) / (jd[use] + jc[use])) ** 2)
    ra, _ = horn(ac[use], ad[use], w)
    pa = np.zeros(3)
    for _ in range(rounds):
        # (R_D − I) p_A + R_A skew(p_C)·a = R_A p_C − p_D   (method.md [14])
        lhs = np.concatenate([rd - np.eye(3), ra @ skew(pc)], axis=2).reshape(-1, 6)
        rhs = (np.einsum("ij,kj->ki", ra, pc) - pd).reshape(-1)
        x, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        pa, a = x[:3], x[3:]
        ra = ra @ expm(a)
        if np.linalg.norm(a) < 1e-12:
            break
    # F_B: points p1 = (F_OT^-1 F_A) origin-part, p2 = F_m^-1 origin-part; p1 = F_B p2.
    p1 = np.einsum("kji,kj->ki", ro, pa - po)
    p2 = -np.einsum("kji,kj->ki", rm, pm)
    rb, pb = horn(p2, p1)
    # Residual: p_m − (F_A^-1 F_OT F_B)·0.
    truth = np.einsum("ji,kj->ki", ra, np.einsum("kij,j->ki", ro, pb) + po - pa)
    residual = np.linalg.norm(pm - truth, axis=1).mean()
    return (ra, pa), (rb, pb), residual


def paired(em, ref, delay_ns):
    t, q, p = em
    qo, po, ok = interpolate(ref, t - delay_ns)
    return qmat(q[ok]), p[ok], qmat(qo[ok]), po[ok]


def latency_search(em, ref):
    def cost(ms):
        rm, pm, ro, po = paired(em, ref, int(ms * 1e6))
        return register(rm, pm, ro, po)[2]

    grid = np.arange(-200.0, 200.0 + 1e-9, 5.0)
    costs = [cost(ms) for ms in grid]
    best = grid[int(np.argmin(costs))]
    lo, hi = best - 5.0, best + 5.0
    g = (np.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    while hi - lo > 0.01:
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    return (lo + hi) / 2


def bernstein_design(p, lo, hi, n):
    u = (p - lo) / (hi - lo)
    k = np.arange(n + 1)
    c = np.array([comb(n, i) for i in k], dtype=float)
    b = c * u[:, :, None] ** k * (1 - u[:, :, None]) ** (n - k)  # (N, 3, n+1)
    return np.einsum("sj,sk,sl->sjkl", b[:, 0], b[:, 1], b[:, 2]).reshape(len(p), -1)


def rotvec(r):
    axis, angle = axis_angle(r)
    return axis * angle[:, None]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("calibration")
    ap.add_argument("--registration")
    ap.add_argument("--degree", type=int, default=4)
    ap.add_argument("--no-latency", action="store_true")
    ap.add_argument("--em-tool")
    ap.add_argument("--reference-tool")
    args = ap.parse_args()
    t0 = time.perf_counter()
    em, ref = read_log(args.calibration, args.em_tool, args.reference_tool)
    reg = read_log(args.registration, args.em_tool, args.reference_tool) if args.registration else (em, ref)
    t_parse = time.perf_counter()
    delay = 0.0 if args.no_latency else latency_search(*reg)
    t_latency = time.perf_counter()
    fa, fb, residual = register(*paired(*reg, int(delay * 1e6)))
    t_reg = time.perf_counter()
    rm, pm, ro, po = paired(em, ref, int(delay * 1e6))
    # Truth F* = F_A^-1 F_OT F_B.
    rt = np.einsum("ji,kjl,lm->kim", fa[0], ro, fb[0])
    pt = np.einsum("ji,kj->ki", fa[0], np.einsum("kij,j->ki", ro, fb[1]) + po - fa[1])
    e = pm - pt
    r = rotvec(np.einsum("kji,kjl->kil", rt, rm))
    a = bernstein_design(pm, pm.min(0), pm.max(0), args.degree)
    coef, *_ = np.linalg.lstsq(a, np.hstack([e, r]), rcond=None)
    fit_rms = np.sqrt(np.mean(np.sum((a @ coef - np.hstack([e, r]))[:, :3] ** 2, axis=1)))
    t_fit = time.perf_counter()
    print(json.dumps({
        "frames": {"calibration": int(len(em[0])), "registration": int(len(reg[0][0]))},
        "latency_ms": round(delay, 3), "registration_residual_mm": round(float(residual), 4),
        "fit_rms_mm": round(float(fit_rms), 4), "degree": args.degree,
        "seconds": {"parse": round(t_parse - t0, 3), "latency": round(t_latency - t_parse, 3),
                    "registration": round(t_reg - t_latency, 3), "fit": round(t_fit - t_reg, 3),
                    "total": round(t_fit - t0, 3)}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
