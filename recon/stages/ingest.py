"""Ingest: a folder of photographs → images and cameras in the database, with focal-length priors.

Cameras are grouped by image size and EXIF make/model/focal (one camera for all with
``single_camera``). The focal prior is the user's ``camera_params``, else EXIF (trusted), else
``default_focal_factor * max(width, height)`` (untrusted, as in COLMAP). Files that cannot be used are
listed with the reason in ``ingest.json`` (entries named like images that are not files: folders,
broken links, link loops); the stage fails only when fewer than two are usable. Exact duplicates (the
same content hash) are used once, unless ``keep_duplicates``: the first by name stands for the others,
which are listed under ``duplicates``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from recon import ReconError
from recon.camera import default_params, focal_from_exif, model_id, parse_params
from recon.io.images import ImageError, read_image, scan_images
from recon.workspace import Workspace


@dataclass
class ProbeTask:
    path: str
    max_pixels: int


def probe(task: ProbeTask) -> dict:
    """Decode one file completely; returns its ImageInfo as a dict or the reason it is unusable."""
    try:
        _, info = read_image(Path(task.path), task.max_pixels)
    except ImageError as exc:
        return {"error": str(exc)}
    except MemoryError:
        return {"error": "not enough memory to decode"}
    return {"info": asdict(info)}


def folder_listing(ctx) -> list:
    """What ingest depends on: each candidate file's relative path, size and content hash (not its
    folder or time: a folder moved or copied elsewhere is the same input)."""
    return [(name, size, digest) for name, (size, _, digest) in sorted(ctx.workspace.image_files().items())]


def clear(ws: Workspace) -> None:
    if ws.database_path.exists():
        with ws.database() as db:
            db.clear_all()
    ws.remove(ws.ingest_path)


def run(ctx) -> dict:
    ws, opts, log = ctx.workspace, ctx.options.ingest, ctx.log
    root = ws.images_dir
    scan = scan_images(root, exclude=ws.root)
    rejected = [{"name": name, "reason": reason} for name, reason in sorted(scan.rejected.items())]
    for entry in rejected:
        log.warning(f"[ingest] skipping {entry['name']}: {entry['reason']}")
    if not scan.paths:
        raise ReconError(f"{root}: no JPEG, PNG or TIFF images found")
    files = ws.image_files()
    paths, duplicates, first_of = [], [], {}
    for path in scan.paths:
        name = path.relative_to(root).as_posix()
        digest = files.get(name, [0, 0, name])[2]
        if digest in first_of and not opts.keep_duplicates and not digest.startswith("unreadable"):
            duplicates.append({"name": name, "same_as": first_of[digest]})
            log.warning(f"[ingest] {name} is an exact copy of {first_of[digest]}: used once "
                        "(ingest.keep_duplicates=true keeps copies)")
            continue
        first_of.setdefault(digest, name)
        paths.append(path)
    tasks = [ProbeTask(str(p), opts.max_image_pixels) for p in paths]
    results = {}
    with ctx.progress(len(tasks), "ingest") as bar:
        for task, result in ctx.executor.map_unordered(probe, tasks):
            results[task.path] = result
            bar.update()
    used = []
    for path in paths:
        name = path.relative_to(root).as_posix()
        result = results[str(path)]
        if "error" in result:
            rejected.append({"name": name, "reason": result["error"]})
            log.warning(f"[ingest] skipping {name}: {result['error']}")
        else:
            used.append((name, result["info"]))
    if len(used) < 2:
        reasons = "; ".join([f"{r['name']}: {r['reason']}" for r in rejected[:5]]
                            + ([f"{len(duplicates)} exact copies of these"] if duplicates else []))
        raise ReconError(
            f"{root}: {len(used)} usable image(s), at least 2 are needed" + (f" ({reasons})" if reasons else "")
        )
    cameras = _group_cameras(used, opts)
    with ws.database() as db:
        db.clear_all()
        camera_ids = {}
        for key, cam in cameras.items():
            camera_ids[key] = db.add_camera(
                cam["model_id"], cam["width"], cam["height"], cam["params"], cam["prior_focal_length"]
            )
        images = []
        for name, info in used:
            key = _camera_key(info, opts)
            image_id = db.add_image(name, camera_ids[key])
            images.append({"image_id": image_id, "name": name, "camera_id": camera_ids[key], **info})
    record = {
        "images_dir": str(root),
        "images": images,
        "rejected": rejected,
        "duplicates": duplicates,
        "cameras": [
            {"camera_id": camera_ids[k], **{kk: vv for kk, vv in c.items() if kk != "params"},
             "params": list(map(float, c["params"]))}
            for k, c in cameras.items()
        ],
    }
    ws.write_ingest(record)
    return {"found": len(scan.paths), "used": len(used), "rejected": len(rejected), "duplicates": len(duplicates),
            "cameras": len(cameras)}


def _camera_key(info: dict, opts) -> tuple:
    if opts.single_camera:
        return ("single",)
    exif = info["exif"]
    return (info["width"], info["height"], info["make"], info["model"], exif.get("FocalLength"),
            exif.get("FocalLengthIn35mmFilm"))


def _group_cameras(used: list[tuple[str, dict]], opts) -> dict[tuple, dict]:
    model = opts.camera_model.upper()
    mid = model_id(model)
    user_params = parse_params(model, opts.camera_params) if opts.camera_params else None
    groups: dict[tuple, dict] = {}
    for name, info in used:
        key = _camera_key(info, opts)
        group = groups.get(key)
        if group is None:
            w, h = info["width"], info["height"]
            exif_focal = focal_from_exif(info["exif"], w, h)
            if user_params is not None:
                params, source, trusted = user_params, "user", True
            elif exif_focal is not None:
                params, source, trusted = default_params(model, exif_focal[0], w, h), exif_focal[1], True
            else:
                focal = opts.default_focal_factor * max(w, h)
                params, source, trusted = default_params(model, focal, w, h), "default", False
            groups[key] = group = {
                "model": model, "model_id": mid, "width": w, "height": h, "params": params,
                "prior_focal_length": trusted, "focal_source": source, "make": info["make"],
                "model_name": info["model"], "num_images": 0,
            }
        elif (info["width"], info["height"]) != (group["width"], group["height"]):
            raise ReconError(
                f"--single-camera needs images of one size: {name} is {info['width']}×{info['height']}, "
                f"others are {group['width']}×{group['height']}"
            )
        group["num_images"] += 1
    return groups
