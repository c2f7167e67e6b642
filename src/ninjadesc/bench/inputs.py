"""Everything a bench reads, checked before its first cell: a missing weight file, a malformed
sequence, a face photo among the training photos or a scene without ground truth for every image
is refused in seconds, not after the hours of training that come before the cells that read it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ninjadesc.config import Config
from ninjadesc.data.images import IMAGE_EXTENSIONS
from ninjadesc.utils import NinjaError

if TYPE_CHECKING:
    from ninjadesc.bench.cells import Cells


def _holds_images(folder: Path, nested: bool) -> bool:
    """Image files in ``folder`` (``nested``: at any depth, as the scene's image list reads them)."""
    files = folder.rglob("*") if nested else folder.iterdir()
    return any(p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".") for p in files)


def sfm_scenes(folder: str | Path) -> list[Path]:
    """The scenes of ``--sfm DIR``: DIR itself when it is one (images directly in it, or an ``images/``
    folder), else its sub-folders that hold images, in ``images/`` or in the sub-folder, at any depth
    (a scene's image list takes nested folders too)."""
    from ninjadesc.sfm.features import scene_root

    folder = Path(folder)
    if not folder.is_dir():
        raise NinjaError(f"--sfm {folder} is not a folder")
    images = folder / "images"
    if (images.is_dir() and _holds_images(images, True)) or _holds_images(folder, False):
        return [folder]
    scenes = sorted(d for d in folder.iterdir() if d.is_dir() and _holds_images(scene_root(d), True))
    if not scenes:
        raise NinjaError(f"--sfm {folder} holds no scene (a folder of images, or of images/ and gt_cameras/)")
    return scenes


def check_scene(cfg: Config, scene: Path) -> None:
    """What ``sfm`` and ``localize`` need of a scene: pycolmap, two images or more and, where it has
    ``gt_cameras/``, ground truth of the images' size for every image and a query split that leaves a map."""
    from ninjadesc.sfm.database import require_pycolmap
    from ninjadesc.sfm.features import scene_images
    from ninjadesc.sfm.gt import read_gt
    from ninjadesc.sfm.localize import split_queries

    require_pycolmap()
    try:
        root, names = scene_images(scene)
        gt_dir = scene / "gt_cameras"
        if gt_dir.is_dir():
            gt = read_gt(gt_dir, names, root)  # with the image root: ground truth of another image size is refused
            missing = [n for n in names if n not in gt]
            if missing:
                raise NinjaError(f"localisation needs ground truth for every image; {gt_dir} has none for "
                                 f"{len(missing)}: {', '.join(missing[:5])}")
            split_queries(names, cfg.sfm.query_every)
    except NinjaError as e:
        raise NinjaError(f"--sfm scene {scene}: {e}") from e


def check_out(b: Cells) -> None:
    """``--out`` is new, empty or a bench's own folder: the bench writes ``results.json``,
    ``report.md``, ``report.html`` and figures there, replacing earlier ones, so a folder of other
    files is refused rather than written into."""
    out = b.out
    if not out.exists():
        return
    if not out.is_dir():
        raise NinjaError(f"--out {out} is a file: give a folder for the bench")
    entries = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    # what a bench writes first: its summary, the mean-image cell, a base's cells
    if not entries or {"results.json", "mean-image", *b.bases} & set(entries):
        return
    raise NinjaError(f"--out {out} holds files that are not a bench's ({', '.join(entries[:3])}"
                     f"{', …' if len(entries) > 3 else ''}), and the bench writes its report there: give a new or "
                     f"empty folder")


def check_inputs(b: Cells) -> None:
    """Refuse any input the bench's cells would refuse later (bases and weights, sequences, face
    photos, the subspace baseline's decoy photos, SfM scenes; the attack names are checked when the bench is made), and an ``--out`` that
    is not the bench's."""
    check_out(b)
    from ninjadesc.data.sequences import read_sequence_roots
    from ninjadesc.features.descriptors import build_base

    extra = [n for n in b.weights if n not in b.bases]
    if extra:
        raise NinjaError(f"--weights names {extra[0]!r}, which is not one of --bases {','.join(b.bases)}: add it to "
                         f"--bases or drop its --weights")
    for base in b.bases:
        try:
            build_base(base, b.weights.get(base))  # an unknown name, a missing or unfit weight file
        except NinjaError as e:
            # the bench names each base's file: --weights NAME=FILE
            raise NinjaError(f"--bases {base}: {str(e).replace('--weights FILE', f'--weights {base}=FILE')}") from e
    if b.model is not None:
        check_model(b)
    if not b.sequences:
        raise NinjaError("no sequence folders given (--sequences DIR, repeatable)")
    read_sequence_roots(b.sequences)
    if b.face_images is not None:
        from ninjadesc.evaluation.attack import check_disjoint
        from ninjadesc.evaluation.faces import FaceDetector

        try:
            check_disjoint(b.images["train"], b.images["val"], b.face_images)
        except NinjaError as e:  # the face photos stand in for the test photos there
            raise NinjaError(f"--faces: {e}") from e
        FaceDetector()  # OpenCV and its face cascade
    if b.subspace_dims():
        from ninjadesc.data.images import image_set

        decoys = image_set(b.cfg.subspace.database)  # a missing or empty folder is refused here
        shared = set(decoys.by_content()) & set(b.images["test"].by_content())
        if shared:
            raise NinjaError(f"--baselines subspace: {len(shared)} photo(s) of subspace.database "
                             f"{b.cfg.subspace.database} are test photos; the decoys must come from other photos")
    for scene in b.sfm_scenes:
        check_scene(b.cfg, scene)


def check_model(b: Cells) -> None:
    """``--model``: a NinjaDesc of the bench's base that never saw the test photos, and no attack it cannot take."""
    from ninjadesc.evaluation.attack import check_run_photos
    from ninjadesc.evaluation.spec import resolve

    desc = resolve(b.model, b.weights.get(b.bases[0]))  # a missing folder, an unknown name, a bad checksum
    if desc.kind != "run":
        raise NinjaError(f"--model takes a training run folder or pretrained:NAME (optionally as noise:SIGMA:…), got "
                         f"{b.model!r} (raw:, kponly: and the other descriptors are rows of every bench already)")
    if desc.base.name != b.bases[0]:
        raise NinjaError(f"--model {b.model} is a NinjaDesc of {desc.base.name}, not of --bases {b.bases[0]}: "
                         f"drop --bases or name its base")
    check_run_photos(desc.run, b.images["test"])
    if "adaptive" in b.attack_names and not (b.model_parts()[0] / "inversion.safetensors").is_file():
        raise NinjaError(f"--attacks adaptive fine-tunes a run's co-trained adversary, which {b.model} does not "
                         f"ship: drop adaptive from --attacks")
