#!/usr/bin/env python3
"""OpenCV's hand-eye and robot-world/hand-eye solvers on emcal pose pairs (a reference for emcal's
registration; tests/registration_opencv.rs compares the two).

How to run
----------
    bash .ci/python-env                 # creates .venv with opencv-python-headless==4.10.0.84
    .venv/bin/python tests/python/opencv_registration.py PAIRS.json OUT.json

or let the Rust test drive it:

    EMCAL_PYTHON=$(bash .ci/python-env) cargo test --test tests registration_opencv -- --nocapture

Input (PAIRS.json): {"pairs": [{"em": POSE, "reference": POSE}, ...]} where POSE is either
{"q": [w, x, y, z], "t": [x, y, z]} (mm) or {"matrix": 4x4 row-major nested list}. "em" is F_m(k)
(sensor S in field-generator coordinates G), "reference" is F_OT(k) (marker body B in W).

Several data sets can go in one call: {"datasets": [{"pairs": [...]}, ...]}.

Output (OUT.json): {"opencv": VERSION, "methods": {NAME: {"f_a": POSE, "f_b": POSE}},
"failed": {NAME: message}}, POSE as {"q", "t"}; F_A maps G into W, F_B maps S into B. For
"datasets" input: {"opencv": VERSION, "results": [{"methods": ..., "failed": ...}, ...]}, in order.

Mapping emcal's equation F_A · F_m(k) = F_OT(k) · F_B  onto OpenCV
------------------------------------------------------------------
* calibrateRobotWorldHandEye solves  A X = Z B  with A = world2cam (cTw), X = base2world (wTb),
  Z = gripper2cam (cTg), B = base2gripper (gTb).  Rewriting ours as
  F_OT(k)⁻¹ · F_A = F_B · F_m(k)⁻¹  gives  A = F_OT⁻¹, X = F_A, Z = F_B, B = F_m⁻¹.
  Methods: SHAH, LI.
* calibrateHandEye solves  A X = X B  from absolute poses gripper2base (bTg) and target2cam (cTt),
  with bTg(k) · gTc · cTt(k) = bTt constant (it forms the relative motions between the stations
  itself).  Ours as  F_m(k) · F_B⁻¹ · F_OT(k)⁻¹ = F_A⁻¹  gives  gripper2base = F_m, target2cam =
  F_OT⁻¹, cam2gripper = F_B⁻¹ and base2target = F_A⁻¹; F_A is then recovered by averaging
  F_m(k) · F_B⁻¹ · F_OT(k)⁻¹ over k (rotation: the mean rotation matrix projected onto SO(3) by SVD;
  translation: the mean) and inverting.  Methods: TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS.
"""

import json
import sys

import cv2
import numpy as np


def quat_to_matrix(q):
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r):
    """Scalar-first unit quaternion of a rotation matrix (Shepperd's method), w >= 0."""
    m = np.asarray(r, dtype=float)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return [float(v) for v in q]


def pose_to_matrix(pose):
    if "matrix" in pose:
        return np.array(pose["matrix"], dtype=float)
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(pose["q"])
    out[:3, 3] = np.array(pose["t"], dtype=float)
    return out


def matrix_to_pose(m):
    return {"q": matrix_to_quat(m[:3, :3]), "t": [float(v) for v in m[:3, 3]]}


def from_rt(r, t):
    out = np.eye(4)
    out[:3, :3] = np.asarray(r, dtype=float)
    out[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return out


def project_rotation(m):
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] = -u[:, -1]
        r = u @ vt
    return r


def robot_world(em, ref, method):
    a = [np.linalg.inv(f) for f in ref]  # world2cam = F_OT⁻¹
    b = [np.linalg.inv(f) for f in em]  # base2gripper = F_m⁻¹
    r_x, t_x, r_z, t_z = cv2.calibrateRobotWorldHandEye(
        [m[:3, :3] for m in a],
        [m[:3, 3].reshape(3, 1) for m in a],
        [m[:3, :3] for m in b],
        [m[:3, 3].reshape(3, 1) for m in b],
        method=method,
    )
    return from_rt(r_x, t_x), from_rt(r_z, t_z)  # X = F_A, Z = F_B


def hand_eye(em, ref, method):
    target2cam = [np.linalg.inv(f) for f in ref]  # F_OT⁻¹
    r_c2g, t_c2g = cv2.calibrateHandEye(
        [m[:3, :3] for m in em],
        [m[:3, 3].reshape(3, 1) for m in em],
        [m[:3, :3] for m in target2cam],
        [m[:3, 3].reshape(3, 1) for m in target2cam],
        method=method,
    )
    cam2gripper = from_rt(r_c2g, t_c2g)  # F_B⁻¹
    f_b = np.linalg.inv(cam2gripper)
    # base2target = F_A⁻¹, one estimate per station, averaged.
    stations = [m @ cam2gripper @ t for m, t in zip(em, target2cam)]
    mean = np.eye(4)
    mean[:3, :3] = project_rotation(sum(s[:3, :3] for s in stations) / len(stations))
    mean[:3, 3] = sum(s[:3, 3] for s in stations) / len(stations)
    return np.linalg.inv(mean), f_b


ROBOT_WORLD = {
    "SHAH": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "LI": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}
HAND_EYE = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def solve_all(pairs):
    em = [pose_to_matrix(p["em"]) for p in pairs]
    ref = [pose_to_matrix(p["reference"]) for p in pairs]
    methods, failed = {}, {}
    for table, solve in ((ROBOT_WORLD, robot_world), (HAND_EYE, hand_eye)):
        for name, flag in table.items():
            try:
                f_a, f_b = solve(em, ref, flag)
                if not (np.all(np.isfinite(f_a)) and np.all(np.isfinite(f_b))):
                    raise ValueError("non-finite result")
                methods[name] = {"f_a": matrix_to_pose(f_a), "f_b": matrix_to_pose(f_b)}
            except (cv2.error, ValueError, np.linalg.LinAlgError) as e:
                failed[name] = str(e)
    return {"methods": methods, "failed": failed}


def main(argv):
    if len(argv) != 3:
        sys.stderr.write("usage: opencv_registration.py PAIRS.json OUT.json\n")
        return 2
    with open(argv[1]) as f:
        data = json.load(f)
    if "datasets" in data:
        out = {"opencv": cv2.__version__, "results": [solve_all(d["pairs"]) for d in data["datasets"]]}
    else:
        out = {"opencv": cv2.__version__, **solve_all(data["pairs"])}
    with open(argv[2], "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
