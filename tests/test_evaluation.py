"""Alignment for the accuracy figures (pure math)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from agrumi.evaluation import ape, umeyama


def test_umeyama_recovers_a_known_similarity_and_se3():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(200, 3))
    R, t = Rotation.random(random_state=1).as_matrix(), np.array([1.0, -2.0, 0.5])
    Re, te, s = umeyama(src, 1.7 * src @ R.T + t, with_scale=True)
    assert np.allclose(Re, R, atol=1e-12) and np.allclose(te, t, atol=1e-12) and np.isclose(s, 1.7)
    noisy = src @ R.T + t + rng.normal(0, 0.01, src.shape)
    Re, te, s = umeyama(src, noisy)
    assert s == 1.0 and np.degrees(Rotation.from_matrix(Re @ R.T).magnitude()) < 0.2 and np.linalg.norm(te - t) < 0.005
    # a mirrored cloud still gets a rotation
    Re, _, _ = umeyama(src, src * [1, 1, -1])
    assert np.isclose(np.linalg.det(Re), 1.0)


def test_se3_aligned_ape_removes_a_rigid_offset_but_not_noise():
    rng = np.random.default_rng(2)
    p_true = rng.normal(size=(300, 3))
    R_true = Rotation.random(300, random_state=3).as_matrix()
    G = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
    p = (p_true + rng.normal(0, 0.002, p_true.shape)) @ G.T + [0.1, 0.0, 0.0]
    R = G @ R_true
    r = ape(p_true, R_true, p, R, "se3")
    ep, er = r["translation_m"], r["rotation_deg"]
    assert 0.002 < np.sqrt(np.mean(ep ** 2)) < 0.0045 and er.max() < 0.05
