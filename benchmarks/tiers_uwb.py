"""The numbers of docs/sensors.md, "The TIERS bag": UWB ranges against OptiTrack.

    python benchmarks/tiers_uwb.py [/work/shared/data/uwb/tiers-shortbag]

Reads every range topic and the mocap of turtlebot1, 3, 4, 5 with swarmcal's own reader and
prints: which mover carries n_3 and n_7 (residual std against the static turtlebot4 / 5), the
residuals (range - mocap distance between the robot centres, xy) of the pairs with mocap at both
ends, one offset per node fitted to their means, the static nodes n_1, n_2, n_6, n_8 fitted
(positions and one common offset) to all ranges, and the /cali odometry's frozen orientation.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np
from scipy.optimize import least_squares

from swarmcal.ros.bag import _yaw, read_bag
from swarmcal.ros.topics import parse_topics

BAG = sys.argv[1] if len(sys.argv) > 1 else "/work/shared/data/uwb/tiers-shortbag"
PAIRS = [(1, 2), (1, 3), (1, 4), (1, 5), (1, 6), (1, 7), (1, 8), (2, 3), (2, 4), (2, 5), (2, 6), (2, 7), (2, 8),
         (3, 4), (3, 5), (3, 6), (3, 7), (3, 8), (4, 5), (4, 6), (4, 7), (4, 8), (5, 6), (5, 8), (6, 7), (6, 8),
         (7, 5), (7, 8)]
MOCAP = {1: "turtlebot1_cap", 3: "turtlebot3_cap", 4: "turtlebot4_cap", 5: "turtlebot5_cap"}
STATIC = [1, 2, 6, 8]


def topic_map():
    """Every node a landmark (so that any pair may be read), every mocap body a robot's ground truth."""
    text = "dimension = 2\nstep = 0.5\n"
    for k in range(1, 9):
        text += f'[[landmark]]\nid = "L{k}"\nposition = [0.0, 0.0]\n'
    for k, body in MOCAP.items():
        text += (f'[[robot]]\nid = "t{k}"\nodometry = "/cali/turtle0{k}/odom"\n'
                 f'groundtruth = "/vrpn_client_node/{body}/pose"\nstart = "groundtruth"\n'
                 f'[[robot.tag]]\nid = "n_{k}"\nposition = [0.0, 0.0]\nstd = 0.1\n')
    for a, b in PAIRS:   # a tag at one end at least: nodes 2, 6, 8 ... are landmarks L2, L6, L8
        ends = [f"n_{x}" if x in MOCAP else f"L{x}" for x in (a, b)]
        if any(e.startswith("n_") for e in ends):
            text += f'[[range]]\ntopic = "/uwb/tof/n_{a}/n_{b}/distance"\nfrom = "{ends[0]}"\nto = "{ends[1]}"\n'
    return parse_topics(text, "tiers_uwb.py")


def main() -> None:
    topics = topic_map()
    data = read_bag(BAG, topics)
    rd = data.ranges
    print(f"{len(rd.t)} ranges read, skipped {rd.skipped}")
    gt = {k: data.topics[f"/vrpn_client_node/{b}/pose"] for k, b in MOCAP.items()}

    def at(robot: int, t: np.ndarray) -> np.ndarray:
        g = gt[robot]
        return np.stack([np.interp(t, g.t, g.position[:, j]) for j in (0, 1)], axis=1)

    def pair(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        name = {f"n_{a}", f"L{a}"}, {f"n_{b}", f"L{b}"}
        sel = (np.isin(rd.source, list(name[0])) & np.isin(rd.target, list(name[1]))) | (
            np.isin(rd.source, list(name[1])) & np.isin(rd.target, list(name[0])))
        return rd.t[sel], rd.range[sel]

    print("\nwhich mover carries n_3, n_7: residual std (mean) against the static turtlebot4, turtlebot5")
    for node, robot in itertools.product((3, 7), (1, 3)):
        cells = []
        for other in (4, 5):
            t, r = pair(node, other)
            e = r - np.linalg.norm(at(robot, t) - at(other, t), axis=1)
            cells.append(f"{e.std():.3f} ({e.mean():+.2f})")
        print(f"  n_{node} on turtle0{robot}: " + ", ".join(cells))

    body = {3: 3, 7: 1, 4: 4, 5: 5}   # node -> mocap robot, as found above
    print("\nmocap-known pairs: residual mean, std, median, robust std (1.4826 MAD), > / < median +- 0.3 m")
    means = {}
    for a, b in PAIRS:
        if a in body and b in body:
            t, r = pair(a, b)
            e = r - np.linalg.norm(at(body[a], t) - at(body[b], t), axis=1)
            med = np.median(e)
            means[(a, b)] = e.mean()
            print(f"  n_{a}-n_{b}: {len(e)} ranges, {e.mean():+.3f} {e.std():.3f} {med:+.3f} "
                  f"{1.4826 * np.median(abs(e - med)):.3f} {np.sum(e - med > 0.3)} {np.sum(e - med < -0.3)}")
    nodes = sorted(body)
    A = np.array([[float(n in p) for n in nodes] for p in means])
    b_node, *_ = np.linalg.lstsq(A, np.array(list(means.values())), rcond=None)
    print("  one offset per node (r = d + b_i + b_j): " + ", ".join(f"n_{n} {v:.3f}" for n, v in zip(nodes, b_node)))

    def pos(x: np.ndarray, node: int, t: np.ndarray) -> np.ndarray:
        if node in body:
            return at(body[node], t)
        return np.broadcast_to(x[2 * STATIC.index(node):2 * STATIC.index(node) + 2], (len(t), 2))

    rows = [(a, b, *pair(a, b)) for a, b in PAIRS if {a, b} & set(body)]

    def residual(x: np.ndarray) -> np.ndarray:
        return np.concatenate([r - np.linalg.norm(pos(x, a, t) - pos(x, b, t), axis=1) - x[-1] for a, b, t, r in rows])

    rng = np.random.default_rng(0)
    fits = [least_squares(residual, np.r_[rng.uniform([-1, -1] * 4, [8, 10] * 4), 0.3]) for _ in range(20)]
    x = min(fits, key=lambda f: f.cost).x
    print(f"\nstatic nodes (ranges with a mocap end, one common offset {x[-1]:.3f} m, rms {residual(x).std():.3f} m): "
          + ", ".join(f"n_{n} ({x[2 * i]:.2f}, {x[2 * i + 1]:.2f})" for i, n in enumerate(STATIC)))

    print("\n/cali odometry: distinct orientations, start vs mocap")
    for k in (1, 3):
        od = data.topics[f"/cali/turtle0{k}/odom"]
        yaw = _yaw(od.quaternion)
        print(f"  turtle0{k}: {len(np.unique(yaw))} distinct yaw in {len(yaw)} messages ({np.degrees(yaw[0]):.1f} deg); "
              f"mocap yaw {np.degrees(_yaw(gt[k].quaternion[:1])[0]):.1f} -> {np.degrees(_yaw(gt[k].quaternion[-1:])[0]):.1f} deg; "
              f"first position {np.linalg.norm(od.position[0, :2] - at(k, od.t[:1])[0]):.3f} m from mocap")


if __name__ == "__main__":
    main()
