"""Lumbar vertebra CT phantoms: the project's embedded default data.

No public spine CT can be downloaded here, so the demo, training and tests use synthetic cases
that look like the paper's data (Li et al., MIDL 2023, Sec. 3): a complete central lumbar vertebra
(``level``, L1-L5; L3 by default, VerSe label 22) with its ten sub-regions (SP, RL, LL, RTP, LTP, RAP,
LAP, RP, LP, VB) and its partial neighbours above and below (VerSe labels one less and one more, L2 and
L4 for L3), cut off by the image border. Above L1 the neighbour is shaped like an L1 (a stand-in for
T12, label 19), below L5 like an L5 (a stand-in for the sacrum, label 26): only a part of each shows.

Geometry. Each vertebra is an implicit solid built in a vertebra-local anatomical frame (mm,
+x patient right, +y anterior, +z superior, origin at the centre of the vertebral body's
posterior wall): one smooth signed-distance primitive per part (a waisted superelliptic cylinder
for the body, tapered rounded boxes along a centre-line for the processes, laminae and
pedicles), combined by a polynomial smooth-min (blend ``BLEND_MM``) and with the vertebral canal
(an elliptic cylinder) smoothly subtracted, so the bone is one solid ring around an open canal.
A voxel's sub-region is the part whose primitive is the most inside (smallest distance; ties go
to the part listed first in :data:`gnnreg.SUBREGIONS`), so the ten labels partition the mask.

Size. The parts' dimensions come from published lumbar morphometry
(:data:`LUMBAR_MORPHOMETRY`: vertebral body width/depth/height, pedicle width/height, canal
width/depth, transverse-process span, spinous-process length for L1-L5) times a subject scale
(:data:`SUBJECT_SCALE`, shared by the three vertebrae of a case), with extra spread of the
transverse and spinous processes (:data:`TP_SCALE`, :data:`SP_SCALE`). The transverse processes
are thin and sweep back as real ones do (:data:`TP_THICKNESS_MM`, :data:`TP_SWEEP_DEG`; generator
version 3: before it they were thick bars straight out, and a U-Net trained on them segmented hardly
any real transverse process). Over seeds the L3's
whole-vertebra extents cover those of real lumbar CTs (left-right, anterior-posterior and
superior-inferior; tests/test_phantoms.py checks the range), large vertebrae included; each
case's measured size (:func:`vertebra_sizes`) is in its ``params["sizes"]`` and in the dataset's
``sizes.csv``.

Variability. Every part has its own size and angle jitter (left and right sampled separately),
the vertebra is posed (rotation about each axis, offset inside the field of view) and warped by a
smooth random displacement of a few low-frequency sine modes (:func:`data_modules.phantom_warp.warp`). Disc spaces range
from narrow (endplates nearly in contact) to healthy; the inferior articular processes sit inside
the superior ones of the vertebra below (facet joints in contact).

Intensities (HU), as real CT shows them. Soft tissue (subcutaneous fat, then a fat/muscle mix
with psoas, erector spinae and quadratus lumborum muscles, aorta and vena cava, plain or
contrast-enhanced, viscera in front, air behind the skin), CSF in the canal, discs, and bone: a
thin bright cortex (thinner over the body than over the slender posterior elements; from as faint
and thin as a real process's on a clinical CT to dense: :data:`CORTICAL_HU`,
:data:`POSTERIOR_CORTEX_MM`) over
cancellous bone of lower density with a trabecular-like texture (band-pass noise of millimetre
grain). The anatomy is rendered analytically on the signed distance d: a layer boundary at depth
t contributes ``(I_in - I_out) * Phi((-d - t) / sigma)`` with ``sigma^2 = RENDER_BLUR_MM^2 +
spacing^2 / 12`` (exact for a locally flat surface), so a coarse phantom shows the same anatomy as a
fine one without staircase aliasing. Then the scanner (:mod:`.scanner`), randomised where real
scanners differ: calibration scale and offset, in-plane reconstruction kernel and slice thickness
(anisotropic blur), an acquisition grid of random in-plane and between-slice spacing (:mod:`.scanner`) with
spatially correlated noise of random level and grain added there, linear resampling to the output
spacing, and (half the cases) a circular reconstruction field of view with padding outside it,
always clear of the central vertebra by :data:`MARGIN_MM`.

Orientation. The scene is defined in world (RAS mm) coordinates; the voxel grid is a box of
:data:`FOV_MM` around the central vertebra, optionally tilted (``oblique_deg``) and stored in any
axis-code order (``orientation``), with the affine describing it, so world positions of every
structure do not depend on how the array is stored.


The package: :mod:`.anatomy` (levels, signed-distance parts, morphometry, pose and warp, soft
tissue), :mod:`.rendering` (the analytic HU render), :mod:`.scanner` (the simulated scanner),
:mod:`.case` (one case: :func:`make_phantom`) and :mod:`.writer` (a data set:
:func:`write_phantom_dataset`).
"""

from data_modules.phantoms.anatomy import (
    FOV_MM,
    LEVEL_LABELS,
    LEVELS,
    LUMBAR_MORPHOMETRY,
    MARGIN_MM,
    ROLES,
    SP_SCALE,
    SUBJECT_SCALE,
    TP_SCALE,
    TP_SWEEP_DEG,
    TP_THICKNESS_MM,
    scene_levels,
)
from data_modules.phantoms.case import (
    CORTICAL_HU,
    GENERATOR_VERSION,
    POSTERIOR_CORTEX_MM,
    PhantomCase,
    make_phantom,
    vertebra_sizes,
)
from data_modules.phantoms.writer import case_level, case_seed, dataset_levels, dataset_metadata, write_phantom_dataset

__all__ = ["CORTICAL_HU", "FOV_MM", "GENERATOR_VERSION", "LEVELS", "LEVEL_LABELS", "LUMBAR_MORPHOMETRY", "MARGIN_MM",
           "POSTERIOR_CORTEX_MM", "ROLES", "SP_SCALE", "SUBJECT_SCALE", "TP_SCALE", "TP_SWEEP_DEG", "TP_THICKNESS_MM",
           "PhantomCase", "case_level", "case_seed", "dataset_levels",
           "dataset_metadata", "make_phantom", "scene_levels", "vertebra_sizes", "write_phantom_dataset"]
