"""Peer check (issue 19): our free-network adjustment vs AICON 3D Studio on its own project.

Data: ../shared/data/aicon_network_jaicov (JAICOV's example, GPL-3). Ours reads only `.phc`,
`.ior` (initial camera) and `.scale`, orients from scratch and adjusts; AICON's results
(`.obc`, `.eor`, the protocol `example.htm`) are read here only, to compare. Point 1087 is left
out on both sides: AICON computed no coordinate for it (it is absent from its `.obc`), although
the `.phc` marks its 4 rays active. Nothing was tuned on this network: the weights (0.0005 mm)
and the outlier test value (4.706) are AICON's protocol settings, the model's form was checked
against AICON's residuals.

Variants: "ours" (every image point sigma 0.0005 mm); "ours, AICON's weights": four image
points (images 48 and 54, both with 5 rays) get sigma 0.005 mm as in AICON's protocol table,
which its outlier passes set; nothing in the input files says so. Points and orientations are
compared after a 7-parameter similarity (our datum is the inner constraint about our own
start, AICON's about its own); our covariance is rotated into AICON's frame for the sigmas.

Second table: honesty of our sigmas where the truth is known (not tuned on either): the
synthetic network of `ivmp_core.simulation.target_network` (24 images, 49 points, image noise
0.0005 mm), oriented from scratch from a wrong camera (c +0.2 %, A1/A2 -20 %), per seed: RMS
error / RMS sigma per axis after a rigid fit onto the truth (the datum's own degrees of
freedom), the share of |error| < 1.96 sigma (95 % expected), and s0 / the true noise.

Usage: .venv/bin/python bench/aicon_peer.py [--seeds 10]
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import numpy as np

from ivmp_core.photogrammetry.aicon_format import parse_eor, parse_obc
from ivmp_core.photogrammetry.aicon_network import AiconProject, NetworkParams
from ivmp_core.photogrammetry.photogrammetric_camera import INTERIOR_NAMES, rotation_from_angles

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "aicon_network_jaicov"
AICON_S0_MM = 0.000405
AICON_REDUNDANCY = 18804
AICON_DEWEIGHTED = ((48, 27, 0.005), (48, 49, 0.005), (48, 60, 0.005), (54, 49, 0.005))
PROTOCOL_NAMES = {"Ck": "c", "Xh": "xh", "Yh": "yh", "A1": "a1", "A2": "a2", "B1": "b1", "B2": "b2"}


def protocol_interior(text: str) -> dict[str, tuple[float, float]]:
    """AICON's adjusted interior parameters and sigmas from its protocol (free ones only)."""
    out = {}
    for key, name in PROTOCOL_NAMES.items():
        m = re.search(rf"{key}\s*:\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)", text)
        out[name] = (float(m.group(1)), float(m.group(2)))
    return out


def protocol_correlation(text: str) -> np.ndarray:
    """AICON's 7 x 7 interior correlation matrix (Ck Xh Yh A1 A2 B1 B2) from its protocol."""
    block = [ln for ln in text[text.index("Korrelation:") :].splitlines()[1:10] if ln.strip()][:7]
    corr = np.eye(7)
    for i, line in enumerate(block):
        values = [float(v) for v in line.split()[1:]]
        corr[i, : len(values)] = values
        corr[: len(values), i] = values
    return corr


def similarity(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares s, R, t with b ~ s R a + t (Umeyama)."""
    ca, cb = a.mean(0), b.mean(0)
    u, sv, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, np.linalg.det(u @ vt)])
    rot = u @ d @ vt
    s = float(np.trace(np.diag(sv) @ d) / np.sum((a - ca) ** 2))
    return s, rot, cb - s * rot @ ca


def run(label: str, params: NetworkParams, project: AiconProject, aicon: dict) -> list[str]:
    from ivmp_core.photogrammetry.aicon_format import parse_phc, parse_scale
    from ivmp_core.photogrammetry.aicon_network import adjust_from_start, network_inputs
    from ivmp_core.photogrammetry.network_start import orient_network
    from ivmp_core.photogrammetry.photogrammetric_camera import parse_ior

    t0 = time.perf_counter()
    obs = parse_phc(project.phc, project.names[0])
    cameras = parse_ior(project.ior, project.names[1], params.free_interior)
    data, rows, camera = network_inputs(
        obs, cameras, parse_scale(project.scale), params, project.names
    )
    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    start = orient_network(data, camera, params.start)
    t_orient = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    outcome = adjust_from_start(data, rows, camera, start, params)
    t_adjust, c_adjust = time.perf_counter() - t0, time.process_time() - c0
    r = outcome.result
    ids = outcome.data.point_ids
    obc = np.array([aicon["obc"][int(p)] for p in ids])
    s, rot, t = similarity(r.points, obc[:, :3])
    diff_um = 1000 * ((s * (rot @ r.points.T).T + t) - obc[:, :3])
    cov = s**2 * np.einsum("ij,pjk,lk->pil", rot, r.point_cov_mm2, rot)
    ratio = np.sqrt(np.einsum("pii->pi", cov)) / obc[:, 3:]
    eor = np.array([aicon["eor"][int(i)] for i in outcome.data.image_ids])
    centre_mm = (s * (rot @ r.poses[:, :3].T).T + t) - eor[:, :3]
    r_ours = rot @ rotation_from_angles(r.poses[:, 3:])
    r_aicon = rotation_from_angles(eor[:, 3:])
    rel = np.einsum("nji,njk->nik", r_aicon, r_ours)
    ang_urad = 1e6 * np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    lines = [
        f"== {label}: {len(outcome.data.image_ids)} images, {len(ids)} points, "
        f"{int(r.used.sum())} image points, outliers {list(r.outliers)}, left out {list(outcome.left_out)}",
        f"{'quantity':34s} {'ours':>14s} {'AICON':>14s} {'ours/AICON or diff':>20s}",
        f"{'s0 (mm, image)':34s} {r.sigma0_mm:14.7f} {AICON_S0_MM:14.6f} {r.sigma0_mm / AICON_S0_MM:20.4f}",
        f"{'redundancy':34s} {r.redundancy:14d} {AICON_REDUNDANCY:14d} {r.redundancy - AICON_REDUNDANCY:20d}",
        f"{'scale bar 506-507 adjusted (mm)':34s} {r.distance_adjusted_mm[0]:14.5f} {1389.688:14.5f} "
        f"{r.distance_adjusted_mm[0] - 1389.688:20.5f}",
        f"{'similarity scale - 1 (ppm)':34s} {1e6 * (s - 1):14.3f}",
    ]
    for k, axis in enumerate("XYZ"):
        lines.append(
            f"{'point ' + axis + ' diff RMS / max (um)':34s} {np.sqrt(np.mean(diff_um[:, k] ** 2)):14.3f} "
            f"{np.abs(diff_um[:, k]).max():14.3f}"
        )
    for k, axis in enumerate("XYZ"):
        q = ratio[:, k]
        lines.append(
            f"{'sigma ' + axis + ' ours/AICON med [min,max]':34s} {np.median(q):14.4f} "
            f"{'':14s} [{q.min():.3f}, {q.max():.3f}]"
        )
    free = r.camera.free_indices()
    sig = np.sqrt(np.diag(r.interior_cov))
    for j, idx in enumerate(free):
        name = INTERIOR_NAMES[idx]
        val, s_a = aicon["interior"][name]
        lines.append(
            f"{'interior ' + name + ' (diff/sigma_A, s/s_A)':34s} {r.camera.values[idx]:14.7e} {val:14.7e} "
            f"{(r.camera.values[idx] - val) / s_a:9.4f} {sig[j] / s_a:9.4f}"
        )
    cov = r.interior_cov
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    lines.append(
        f"{'interior correlations max |diff|':34s} {np.abs(corr - aicon['corr']).max():14.4f}"
    )
    lines += [
        f"{'centres diff RMS / max (mm)':34s} {np.sqrt(np.mean(centre_mm**2)):14.5f} {np.abs(centre_mm).max():14.5f}",
        f"{'attitude diff RMS / max (urad)':34s} {np.sqrt(np.mean(ang_urad**2)):14.3f} {ang_urad.max():14.3f}",
        f"{'wall: parse + checks (s)':34s} {t_import:14.2f}",
        f"{'wall: orientation from scratch (s)':34s} {t_orient:14.2f}",
        f"{'wall: adjustment incl. cov (s)':34s} {t_adjust:14.2f}   (AICON: 5 s in its protocol)",
        f"{'CPU: adjustment incl. cov (s)':34s} {c_adjust:14.2f}   (all threads; wall > CPU = load)",
    ]
    return lines


def model_check(read, aicon: dict) -> list[str]:
    """Our model's residuals at AICON's own solution against the residuals AICON wrote."""
    from ivmp_core.photogrammetry.photogrammetric_camera import corrections, parse_ior, project

    cam = parse_ior(read("ior"))[0]
    values = cam.values.copy()
    for name, (value, _) in aicon["interior"].items():
        values[INTERIOR_NAMES.index(name)] = value  # the protocol's digits, not the .ior's
    cam = cam.with_values(values)
    rows = np.array([ln.split() for ln in read("phc").splitlines() if ln.strip()], dtype=float)
    rows = rows[(rows[:, 9] > 0) & np.isin(rows[:, 1], list(aicon["obc"]))]
    pts = np.array([aicon["obc"][int(q)][:3] for q in rows[:, 1]])
    poses = np.array([aicon["eor"][int(i)] for i in rows[:, 0]])
    xy, v_aicon = rows[:, 2:4], rows[:, 6:8]
    pr = project(cam, poses, pts)
    ours = pr.xy_mm - xy
    # the alternative reading: corrections at the measured coordinates
    bare = cam.with_values(np.r_[values[:3], np.zeros(7)])  # no corrections: xh + xs
    xs = project(bare, poses, pts).xy_mm - [cam.value("xh"), cam.value("yh")]
    dx, dy, *_ = corrections(cam, xs[:, 0], xs[:, 1])
    dxm, dym, *_ = corrections(cam, xy[:, 0] - cam.value("xh"), xy[:, 1] - cam.value("yh"))
    alt = ours - np.column_stack([dx, dy]) + np.column_stack([dxm, dym])
    rms = lambda a: 1e6 * np.sqrt(np.mean(a**2, axis=0))  # noqa: E731  nm
    return [
        "== model check: residuals at AICON's own solution vs AICON's .phc residuals (nm RMS x, y)",
        f"corrections at projected coordinates (ours)   {rms(ours - v_aicon)[0]:8.1f} {rms(ours - v_aicon)[1]:8.1f}",
        f"corrections at measured coordinates           {rms(alt - v_aicon)[0]:8.1f} {rms(alt - v_aicon)[1]:8.1f}",
        f"AICON's residuals themselves                  {rms(v_aicon)[0]:8.1f} {rms(v_aicon)[1]:8.1f}",
    ]


def synthetic(seeds: int) -> list[str]:
    from ivmp_core.photogrammetry.free_network import adjust_free_network
    from ivmp_core.photogrammetry.network_selection import restrict_network
    from ivmp_core.photogrammetry.network_start import orient_network
    from ivmp_core.simulation.target_network import TRUE_VALUES, simulate

    lines = [
        f"== synthetic network, {seeds} seeds: ours vs the truth",
        f"{'seed':>4s} {'err/sig X':>10s} {'err/sig Y':>10s} {'err/sig Z':>10s} "
        f"{'in 1.96 sig':>12s} {'s0/true':>8s} {'c z-score':>10s}",
    ]
    ratios, cover = [], []
    for seed in range(seeds):
        data, cam, _, pts = simulate(seed=100 + seed)
        start_cam = cam.with_values(TRUE_VALUES * np.r_[1.002, 0, 0, 0.8, 0.8, 0, 0, 0, 1, 1])
        start = orient_network(data, start_cam)
        sub, p0, x0, _ = restrict_network(data, start.poses, start.points)
        r = adjust_free_network(sub, start_cam, p0, x0)
        truth = pts[np.searchsorted(data.point_ids, sub.point_ids)]
        _, rot, t = similarity(r.points, truth)
        err = (rot @ r.points.T).T + (truth.mean(0) - rot @ r.points.mean(0)) - truth
        cov = np.einsum("ij,pjk,lk->pil", rot, r.point_cov_mm2, rot)
        sig = np.sqrt(np.einsum("pii->pi", cov))
        ratio = np.sqrt((err**2).mean(0)) / np.sqrt((sig**2).mean(0))
        inside = float(np.mean(np.abs(err) < 1.96 * sig))
        zc = (r.camera.value("c") - TRUE_VALUES[0]) / np.sqrt(r.interior_cov[0, 0])
        ratios.append(ratio)
        cover.append(inside)
        lines.append(
            f"{seed:4d} {ratio[0]:10.3f} {ratio[1]:10.3f} {ratio[2]:10.3f} {inside:12.3f} "
            f"{r.sigma0_mm / 0.0005:8.3f} {zc:10.2f}"
        )
    q = np.sqrt(np.mean(np.array(ratios) ** 2, axis=0))
    lines.append(
        f"{'all':>4s} {q[0]:10.3f} {q[1]:10.3f} {q[2]:10.3f} {np.mean(cover):12.3f}   (RMS over seeds)"
    )
    return lines


def main() -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="synthetic seeds (0: none)")
    args = parser.parse_args()
    if not DATA.exists():
        print(f"no data at {DATA}", file=sys.stderr)
        return 2
    read = lambda ext: (DATA / f"example.{ext}").read_text(encoding="latin-1")  # noqa: E731
    project = AiconProject(
        read("phc"), read("ior"), read("scale"), ("example.phc", "example.ior", "example.scale")
    )
    aicon = {
        "obc": parse_obc(read("obc")),
        "eor": parse_eor(read("eor")),
        "interior": protocol_interior(re.sub(r"<[^>]+>", " ", read("htm"))),
        "corr": protocol_correlation(re.sub(r"<[^>]+>", " ", read("htm"))),
    }
    print("\n".join(model_check(read, aicon)))
    print()
    base = NetworkParams(exclude_points=(1087,))
    for label, params in (
        ("ours", base),
        ("ours, AICON's weights", base.model_copy(update={"point_sigma_mm": AICON_DEWEIGHTED})),
    ):
        print("\n".join(run(label, params, project, aicon)))
        print()
    if args.seeds:
        print("\n".join(synthetic(args.seeds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
