"""Stage-1 initialisation: visual-hull volume vs shell init and the first-surface depth they give;
splat orientations along the hull's normals.

The demo's stage-1 surface sat ~0.055 behind the GT surface because splat centres filled the whole
visual hull: a ray's first splat lies about a mean free path behind the surface, and a short
schedule cannot move it (docs/pipeline.md, "Stage-1 depth bias"). These tests pin that down on an
analytic sphere.
"""

import pytest
import torch
from _mesh_factories import orbit_cameras, sphere_depth

from irgspp.gaussians import Gaussians2D
from irgspp.raster import rasterize
from irgspp.splat import quat_to_rotmat
from irgspp.train.common import random_quats_about, scene_extent, visual_hull_normals, visual_hull_points
from irgspp.train.config import Stage1Config
from irgspp.train.stage1 import INIT_SCALE_FACTOR

RADIUS = 1.0
N_POINTS = 4000


@pytest.fixture(scope="module")
def views():
    cams = orbit_cameras(24, 3.0, 64, 64, fov=0.9)
    masks = [sphere_depth(c, RADIUS) > 0 for c in cams]
    return cams, masks


def _points(views, shell):
    cams, masks = views
    g = torch.Generator().manual_seed(0)
    return visual_hull_points(cams, masks, N_POINTS, g, shell=shell)[0]


def test_shell_points_hug_the_hull_surface(views):
    vol = _points(views, 0.0).norm(dim=-1)
    shell = _points(views, 0.05).norm(dim=-1)
    assert shell.shape[0] == N_POINTS
    # The 24-view hull of a sphere hardly exceeds it; the shell is 0.05 thick inside the hull, up to
    # ~1 px (0.045 here) more where the silhouette distance is quantised (measured [0.924, 1.017]).
    lo, hi = float(shell.min()), float(shell.max())
    print(f"shell radii [{lo:.3f}, {hi:.3f}], volume radii median {float(vol.median()):.3f}")
    assert lo > RADIUS - 0.1 and hi < RADIUS + 0.05
    # A volume sample fills the interior (median radius ~ 0.79 = 0.5^(1/3) for a ball).
    assert float(vol.median()) < 0.85


def test_shell_thinner_than_a_pixel_keeps_the_boundary_pixels():
    # 16x16 masks: one pixel is ~0.11 scene units at the sphere, so a 0.01 shell is unresolvable;
    # it acts as half a pixel footprint instead of rejecting every candidate.
    cams = orbit_cameras(12, 3.0, 16, 16, fov=0.9)
    masks = [sphere_depth(c, RADIUS) > 0 for c in cams]
    pts = visual_hull_points(cams, masks, 500, torch.Generator().manual_seed(1), shell=0.01)[0]
    r = pts.norm(dim=-1)
    assert pts.shape[0] == 500
    # still a shell (about one pixel thick), not the volume (median radius ~0.79 there)
    assert float(r.min()) > RADIUS - 0.3 and float(r.median()) > 0.88, (float(r.min()), float(r.median()))


def test_shell_rejects_negative(views):
    cams, masks = views
    with pytest.raises(ValueError, match="shell"):
        visual_hull_points(cams, masks, 10, torch.Generator().manual_seed(0), shell=-1.0)
    with pytest.raises(ValueError, match="init_shell"):
        Stage1Config(init_shell=-0.1)


def _first_surface_bias(views, pts, opacity):
    """Median signed (ours - GT) median depth over the GT foreground of 4 views, Stage1Trainer's
    initial splat size, random orientations."""
    cams, masks = views
    ext = scene_extent(pts)
    scale = INIT_SCALE_FACTOR * ext / pts.shape[0] ** (1.0 / 3.0)
    g = Gaussians2D.from_points(
        pts, colors=torch.full_like(pts, 0.5), scale=scale, opacity=opacity, sh_degree=0
    )
    g.quats = torch.randn(g.num, 4, generator=torch.Generator().manual_seed(1))
    errs = []
    for cam, m in zip(cams[:4], masks[:4], strict=True):
        out = rasterize(**g.raster_args(), cameras=cam)
        d = out.median_depth[0, ..., 0]
        ok = m & (d > 0)
        errs.append((d - sphere_depth(cam, RADIUS))[ok])
    return float(torch.cat(errs).median())


def test_volume_init_starts_a_mean_free_path_behind_shell_init_on_the_surface(views):
    vol = _first_surface_bias(views, _points(views, 0.0), 0.5)
    shell = _first_surface_bias(views, _points(views, 0.05), 0.5)
    print(f"initial first-surface depth bias: volume {vol:+.4f}, shell {shell:+.4f} (sphere radius 1)")
    # Measured: volume +0.27 (a mean free path of 4000 splats in the ball), shell +0.05 (its
    # splats lie within 0.05 inside the hull, which hugs the sphere). On the demo scene (hull larger
    # than the objects) the shell starts within 0.01 of the GT depth.
    assert vol > 0.15
    assert -0.02 < shell < 0.06
    assert vol > 4 * shell


# ---- initial orientation along the visual hull (stage1.init_orient) ----------------------------


def _angles_to_sphere_normal(pts, quats):
    """Degrees between each splat's normal (rotation's third column) and the sphere's radial
    direction, sign-free (splats are two-sided)."""
    n = quat_to_rotmat(quats)[:, :, 2]
    radial = pts / pts.norm(dim=-1, keepdim=True)
    return torch.rad2deg(torch.acos((n * radial).sum(-1).abs().clamp(max=1.0)))


@pytest.mark.parametrize("res,n_views,shell", [(64, 24, 0.05), (64, 24, 0.0), (32, 12, 0.05), (16, 8, 0.05)])
def test_hull_normals_follow_the_sphere(res, n_views, shell):
    cams = orbit_cameras(n_views, 3.0, res, res, fov=0.9)
    masks = [sphere_depth(c, RADIUS) > 0 for c in cams]
    pts = visual_hull_points(cams, masks, 2000, torch.Generator().manual_seed(0), shell=shell)[0]
    normals, ok = visual_hull_normals(cams, masks, pts)
    quats = random_quats_about(normals, torch.Generator().manual_seed(1))
    ang = _angles_to_sphere_normal(pts, quats)
    rnd = _angles_to_sphere_normal(
        pts, torch.randn(pts.shape[0], 4, generator=torch.Generator().manual_seed(2))
    )
    # Outward: the normal points away from the centre, not merely along the radial line.
    outward = float(((normals * pts).sum(-1) > 0).float().mean())
    frac, frac_rnd = float((ang < 15).float().mean()), float((rnd < 15).float().mean())
    print(
        f"{res}px {n_views} views shell {shell}: median {float(ang.median()):.2f} deg, "
        f"< 15 deg {frac:.3f} (random {frac_rnd:.3f}), outward {outward:.3f}"
    )
    # Measured: median 2.4-5.7 deg, >= 92% within 15 deg (16 px, 8 views: the hull is a coarse
    # polyhedron there); a random start has ~3% within 15 deg (1 - cos 15).
    assert bool(ok.all())
    assert frac > 0.9 and float(ang.median()) < 8.0
    assert frac_rnd < 0.1
    assert outward > 0.99


def test_random_quats_about_spins_the_tangents_and_keeps_the_normal():
    g = torch.Generator().manual_seed(0)
    n = torch.randn(500, 3, generator=g)
    n = n / n.norm(dim=-1, keepdim=True)
    n[0] = torch.tensor([0.0, 0.0, -1.0])  # antipodal to +z: the shortest arc is a half-turn
    n[1] = torch.tensor([0.0, 0.0, 1.0])
    q = random_quats_about(n, torch.Generator().manual_seed(1))
    r = quat_to_rotmat(q)
    torch.testing.assert_close(r[:, :, 2], n, atol=1e-5, rtol=0)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(500), atol=1e-5, rtol=0)
    # The in-plane turn is random: same normal, different tangents.
    same = random_quats_about(n[1:2].expand(200, 3), torch.Generator().manual_seed(2))
    t_u = quat_to_rotmat(same)[:, :, 0]
    assert float(t_u[:, 0].std()) > 0.5 and float(t_u[:, 1].std()) > 0.5
    # Deterministic given the generator.
    torch.testing.assert_close(q, random_quats_about(n, torch.Generator().manual_seed(1)))


def test_hull_normals_unconstrained_points_and_bad_input():
    cams = orbit_cameras(4, 3.0, 16, 16, fov=0.9)
    full = [torch.ones(16, 16, dtype=torch.bool) for _ in cams]  # no silhouette anywhere
    normals, ok = visual_hull_normals(cams, full, torch.zeros(5, 3))
    assert not bool(ok.any()) and bool((normals == 0).all())
    with pytest.raises(ValueError, match="points"):
        visual_hull_normals(cams, full, torch.zeros(5, 2))
    with pytest.raises(ValueError, match="cameras, masks"):
        visual_hull_normals(cams, full[:2], torch.zeros(5, 3))
    with pytest.raises(ValueError, match="init_orient"):
        Stage1Config(init_orient="sphere")


def test_signed_mask_distance_matches_the_convolution_and_skips_trivial_masks():
    """The hull-normal distance maps (exact transforms in a thread pool, a separable blur as
    summed shifted slices) against scipy's transforms blurred by conv2d; a mask that is all
    foreground or all background gives None; more masks than one chunk keep their order."""
    from scipy.ndimage import distance_transform_edt

    from irgspp.train import common

    masks = []
    for j in range(common._EDT_CHUNK + 3):
        m = torch.zeros(40, 56, dtype=torch.bool)
        m[5 + j % 7 : 33, 9 : 50 - j % 5] = True
        m[15:18, 12 + j % 9 : 40] = False
        masks.append(m)
    masks[3] = torch.ones(40, 56, dtype=torch.bool)
    masks[-1] = torch.zeros(40, 56, dtype=torch.bool)
    blur = 1.0
    out = common._signed_mask_distance(masks, blur)
    r = 3
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / blur) ** 2)
    k = k / k.sum()
    for m, got in zip(masks, out, strict=True):
        if m.all() or not m.any():
            assert got is None
            continue
        e_in = torch.from_numpy(distance_transform_edt(m.numpy())).float().sub(0.5).clamp(min=0)
        e_out = torch.from_numpy(distance_transform_edt((~m).numpy())).float().sub(0.5).clamp(min=0)
        img = torch.nn.functional.pad((e_in - e_out)[None, None], (r, r, r, r), mode="replicate")
        img = torch.nn.functional.conv2d(img, k.view(1, 1, 1, -1))
        want = torch.nn.functional.conv2d(img, k.view(1, 1, -1, 1))[0, 0]
        torch.testing.assert_close(got, want, rtol=0, atol=2e-6 * float(want.abs().max()))
