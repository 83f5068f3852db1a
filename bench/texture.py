"""Texturing measured on a view the reconstruction never saw.

    python bench/texture.py [--scene object] [--views 24] [--held-out 5] [--set texture.smoothness=0.5 ...]
                            [--workspace DIR] [--exposure]

Renders a synthetic scene (``recon synth``), runs recon's default pipeline (through the texture stage)
on every view but one, then renders from that held-out view's true camera — taken into our frame by
the Sim(3) of our camera centres onto the true ones — both ``mesh/textured.glb`` (decimated to
``texture.target_faces``, read back with trimesh) and the full-resolution vertex-coloured
``mesh/mesh.ply``, by ray casting. Prints PSNR and SSIM against the held-out photograph on the
pixels where the scene's true depth is finite and both meshes are hit, the gain of the texture, the
texture stage's wall time and peak memory, and the mesh stage's for reference. ``--workspace DIR``
keeps the scene and the run in DIR and reuses them: only the texture stage runs again. ``--exposure``
photographs each view the reconstruction uses as a phone would: its own exposure (a gain of 0.75–1.25)
and vignetting (brightness falling to 70 % in the corners); the held-out view stays as rendered.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np


def run(images: Path, ws_dir: Path, overrides: list[str]):
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    ws = Workspace(ws_dir)
    ws.create(images)
    run_pipeline(Context(ws, load_options("default", overrides), logging.getLogger("bench"), quiet=True),
                 until="texture")
    return ws


def held_out_camera(ws, scene: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """The true camera of ``name`` in our SfM frame: (K, R, t, width, height)."""
    from recon.eval.poses import align_centres, read_colmap_poses, read_gt_poses
    from recon.synthetic.scenes import load_views

    s, R_a, t_a = align_centres(read_colmap_poses(ws.model_dir(0)), read_gt_poses(scene / "gt" / "sparse"))
    true = next(v for v in load_views(scene) if v.name == name)
    # X_true = s R_a X_ours + t_a, so x = R (s R_a X + t_a) + t ∝ (R R_a) X + (R t_a + t) / s
    return true.K, true.R @ R_a, (true.R @ t_a + true.t) / s, true.width, true.height


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="object")
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--held-out", type=int, default=5, help="index of the view left out")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--workspace", type=Path, help="keep the scene and the run here; rerun only the texture")
    parser.add_argument("--exposure", action="store_true", help="vary exposure and add vignetting (see above)")
    args = parser.parse_args()

    import cv2
    import trimesh

    from recon.io.maps import read_pfm
    from recon.io.ply import read_mesh
    from recon.mesh.render import psnr, render, ssim
    from recon.synthetic.scenes import write_scene

    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.workspace or Path(scratch)
        if not (tmp / "scene" / "scene.json").exists():
            write_scene(args.scene, tmp / "scene", views=args.views)
        scene = tmp / "scene"
        names = sorted(p.name for p in (scene / "images").iterdir())
        held = names[args.held_out]
        (tmp / "images").mkdir(exist_ok=True)
        rng = np.random.default_rng(0)
        for name in names:
            if name == held:
                continue
            if args.exposure:
                photo = cv2.imread(str(scene / "images" / name)).astype(np.float32)
                h, w = photo.shape[:2]
                y, x = np.mgrid[0:h, 0:w]
                r2 = ((x + 0.5 - w / 2) ** 2 + (y + 0.5 - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
                shade = rng.uniform(0.75, 1.25) * (1 - 0.3 * r2)
                cv2.imwrite(str(tmp / "images" / name), np.clip(photo * shade[..., None], 0, 255).astype(np.uint8))
            else:
                shutil.copy(scene / "images" / name, tmp / "images" / name)
        (tmp / "ws" / "mesh" / "textured.glb").unlink(missing_ok=True)  # a removed output: the stage runs again
        ws = run(tmp / "images", tmp / "ws", args.overrides)
        stages = json.loads((ws.root / "summary.json").read_text())["stages"]
        K, R, t, width, height = held_out_camera(ws, scene, held)
        photo = cv2.imread(str(scene / "images" / held))[..., ::-1]
        object_pixels = np.isfinite(read_pfm(scene / "gt" / "depth" / f"{Path(held).stem}.pfm"))

        textured = trimesh.load(ws.mesh_dir / "textured.glb", force="mesh")
        T = np.array(json.loads(ws.transform_path.read_text())["T"])
        R_file = R @ T[:3, :3].T  # the GLB is in the export frame: X_file = T X_sfm
        atlas = np.asarray(textured.visual.material.baseColorTexture.convert("RGB"))
        ours, hit_t = render(textured.vertices, textured.faces, K, R_file, t - R_file @ T[:3, 3], width, height,
                             uv=textured.visual.uv, texture=atlas)
        full = read_mesh(ws.mesh_path)
        coloured, hit_c = render(full.vertices, full.faces, K, R, t, width, height,
                                 vertex_colors=np.asarray(full.visual.vertex_colors))
        mask = object_pixels & hit_t & hit_c
        p_t, p_c = psnr(ours, photo, mask), psnr(coloured, photo, mask)
        s_t, s_c = ssim(ours, photo, mask), ssim(coloured, photo, mask)
        tex, mesh = stages["texture"], stages["mesh"]
        print(f"scene {args.scene}, {len(names) - 1} views, held out {held}; {100 * mask.mean():.1f} % of its "
              "pixels compared")
        print(f"textured  {tex['counts']['faces']:>8} faces: PSNR {p_t:6.2f} dB  SSIM {s_t:.3f}  "
              f"({tex['counts']['charts']} charts, {tex['counts']['atlases']} atlas(es), "
              f"{tex['counts']['untextured_faces']} faces without a view)")
        print(f"vertex-coloured {mesh['counts']['faces']:>6} faces: PSNR {p_c:6.2f} dB  SSIM {s_c:.3f}")
        print(f"texture gain: {p_t - p_c:+.2f} dB PSNR, {s_t - s_c:+.3f} SSIM")
        print(f"texture stage {tex['wall_s']:.1f} s, peak {tex['peak_rss_mb']:.0f} MiB (driver; it runs no "
              f"workers); mesh stage {mesh['wall_s']:.1f} s, peak {mesh['peak_rss_mb']:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
