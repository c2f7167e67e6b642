"""``ninjadesc bench``: the λ sweep — the paper's central experiment on whatever data you have.

For each base descriptor, every cell is a sub-folder of OUT; a cell is finished when its
``metrics.json`` exists under this protocol version and its ``config.yaml`` agrees with the bench's
on every setting the cell depends on (else it is recomputed, with a warning), so an interrupted
bench resumes where it stopped (and a finished one does no work)::

    OUT/mean-image/attack/          the mean training image (no descriptors at all)
    OUT/<base>/raw/attack/          a fresh attacker on the raw base descriptor
    OUT/<base>/raw/utility/         its utility
    OUT/<base>/kponly/attack/       keypoint positions only
    OUT/<base>/stages12/            training stages 1 and 2, once per base (they do not depend on λ)
    OUT/<base>/lam_<λ>/             stage 3 from the shared stage-2 state (a full run folder; λ = 0 is
                                    stage 1 alone, with no joint stage)
    OUT/<base>/lam_<λ>/attack/      a fresh attacker on that NinjaDesc, same budget as the raw one
    OUT/<base>/lam_<λ>/utility/     its utility
    OUT/<base>/<raw|lam_λ>/sfm/<scene>/       with ``--sfm DIR``: ``ninjadesc sfm`` on each scene
    OUT/<base>/<raw|lam_λ>/localize/<scene>/  and ``ninjadesc localize`` where it has gt_cameras/

``--attacks direct,long,adaptive,inverse-mlp,nn,uresnet`` (default ``attack.matrix``:
direct,inverse-mlp) adds, beside each ``attack/``, a cell ``attack_<name>/`` per other attack (on raw
the ones that apply: long, uresnet); each row then carries every attack's figures and gap closed,
and the worst case over them with its own interval, in ``results.json`` (every attack at the
config's attacker seed, against raw's attacker of that seed: :func:`.summary.matrix_row`).

``--baselines subspace`` adds the affine-subspace baseline (Dusmanu et al., CVPR 2021) as rows::

    OUT/<base>/subspace_m<m>/utility/            MMA etc. with the subspace-to-subspace matcher (m = 2, 4)
    OUT/<base>/subspace_m<m>/attack/             a fresh attacker on the descriptors recovered by subspace.recover
    OUT/<base>/subspace_m<m>/attack_<recovery>/  the same through each other recovery (the row's matrix)

``--baselines noise`` adds the base with Gaussian noise on every descriptor (σ = 0.1, 0.25)::

    OUT/<base>/noise_<σ>/utility/           MMA etc. of noise:σ:raw:<base>
    OUT/<base>/noise_<σ>/attack/            a fresh attacker trained on the noisy descriptors
    OUT/<base>/noise_<σ>/attack_transfer/   raw's attacker on them (the row's matrix)

``--model RUN`` (a run folder or ``pretrained:NAME``) benches a NinjaDesc trained before instead of
training one: its λ (from its config) is the one λ row, ``OUT/<base>/lam_<λ>/`` holds that row's cells
and ``model.json`` (the model and its weights' SHA-256; a folder of another NinjaNet's cells is moved
to ``.stale`` first), and nothing is trained. No ``--lams`` or ``--train-seeds`` with it.

Extra attacker seeds (``--seeds 0,1,2``) add sibling cells ``attack_seed<s>/`` to the headline
cells — raw, keypoints only and the default λ (``joint_stage.lam``) — in the same folder; every
other cell has one attacker (the config's seed). Per-image SSIMs are averaged over seeds, and each
λ row carries paired bootstrap 95 % intervals over the test images (:mod:`ninjadesc.evaluation.stats`).

Extra training seeds (``--train-seeds 0,1,2``) train every λ again from scratch under each other
seed (``runtime.seed``: the training pairs, the initialisation, the batches), in sibling cells::

    OUT/<base>/stages12_train<s>/   stages 1–2 under training seed s
    OUT/<base>/lam_<λ>_train<s>/    stage 3 from them, with attack/ (the config's attacker seed) and utility/

A λ row's figures are then the mean over its training seeds (each seed's per-image SSIM first
averaged over that cell's attacker seeds), and its intervals resample the training seeds as well as
the test images (:mod:`ninjadesc.evaluation.stats`; λs are paired by seed as by image). The extra
attacker seeds, the attack matrix, SfM, faces and the reconstructions figure stay on the config's
training seed, the cells without a suffix.

``--faces DIR`` scores every row's direct attacker (trained on the usual photos) on the face photos
in DIR, with the rate at which a face detector finds the original's face in the reconstructions
(:mod:`ninjadesc.evaluation.faces`), and draws ``faces.png``.

Every input (the bases and their weight files, the sequences, the attack names, the face photos,
the SfM scenes with their ground truth and query split) is checked before the first cell, so a bad
one is refused in seconds rather than after hours of training.

The cells form one plan (:mod:`.plan`: each cell with the cells it waits for); one executor runs it,
in this process in the plan's order or, with ``--jobs N``, side by side in N processes
(:mod:`ninjadesc.jobs`; stages 1–2 first, then the joint stages and the attacks that wait on them),
the CPU cores shared out between them; each cell gives the numbers it gives alone with that many
threads. Then every cell is read back from its folder (:mod:`.summary`) and summarised.

Then ``results.json``, ``tradeoff.png``, ``reconstructions.png``, ``report.md`` and ``report.html``.

Modules: :mod:`.cells` (what one cell computes, and when a finished one is stale), :mod:`.inputs`
(the checks before the first cell), :mod:`.plan` (the cell graph and its executor),
:mod:`.summary` (reading the cells back into rows and ``results.json``), :mod:`.runner`
(:class:`Bench`: all of it in order, then the faces and the report).
"""

from ninjadesc.bench.cells import ATTACKS, default_lams, lam_config, lam_name, train_suffix
from ninjadesc.bench.runner import Bench
from ninjadesc.bench.summary import attack_row, lambda_curve, matrix_row, summarise, train_seed_row, utility_row

__all__ = ["ATTACKS", "Bench", "attack_row", "default_lams", "lam_config", "lam_name", "lambda_curve", "matrix_row",
           "summarise", "train_seed_row", "train_suffix", "utility_row"]
