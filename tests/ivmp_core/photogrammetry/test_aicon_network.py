"""The real AICON network (JAICOV example): our adjustment from scratch against AICON's results."""

import numpy as np
import pytest

from ivmp_core.photogrammetry.aicon_format import parse_obc
from ivmp_core.photogrammetry.aicon_network import AiconProject, NetworkParams, adjust_aicon_project
from tests.conftest import shared_data


def test_real_network_reproduces_aicon():
    folder = shared_data("aicon_network_jaicov")
    read = lambda ext: (folder / f"example.{ext}").read_text(encoding="latin-1")  # noqa: E731
    project = AiconProject(read("phc"), read("ior"), read("scale"))
    outcome = adjust_aicon_project(project, NetworkParams(exclude_points=(1087,)))
    r = outcome.result
    assert r.redundancy == 18804 and outcome.left_out == () and r.outliers == ()
    assert r.sigma0_mm == pytest.approx(0.000405, rel=0.01)
    obc = parse_obc(read("obc"))
    ref = np.array([obc[int(p)] for p in outcome.data.point_ids])
    # similarity onto AICON's datum, then per-axis RMS difference < 0.5 um
    a, b = r.points, ref[:, :3]
    ca, cb = a.mean(0), b.mean(0)
    u, sv, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, np.linalg.det(u @ vt)])
    rot = u @ d @ vt
    s = np.trace(np.diag(sv) @ d) / np.sum((a - ca) ** 2)
    diff = s * (rot @ (a - ca).T).T + cb - b
    assert np.all(np.sqrt((diff**2).mean(0)) < 0.0005)
    cov = np.einsum("ij,pjk,lk->pil", rot, r.point_cov_mm2, rot)
    ratio = np.sqrt(np.einsum("pii->pi", cov)) / ref[:, 3:]
    assert np.all(np.abs(np.median(ratio, axis=0) - 1) < 0.03)
    aicon = {
        "c": (-28.78507, 2.513178e-4),
        "a1": (-1.096069e-4, 2.978787e-8),
        "b2": (-8.644540e-6, 1.043919e-7),
    }
    for name, (value, sigma) in aicon.items():
        assert abs(r.camera.value(name) - value) < 0.2 * sigma, name
