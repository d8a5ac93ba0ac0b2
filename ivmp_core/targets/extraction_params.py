"""Parameters of target extraction (`ivmp_core.targets.detection.detect_targets`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from ivmp_core.params import Params
from ivmp_core.targets.code_families import FAMILY_NAMES, CodeFamily, code_family
from ivmp_core.targets.codes import CodeRingGeometry
from ivmp_core.targets.ellipse_fit import EllipseFitParams
from ivmp_core.targets.grey_image import Channel

CodeFamilyName = Literal["aicon12", "aicon14", "cern14", "auto"]


class ExtractionParams(Params):
    """Settings of `detect_targets`; the defaults suit IVMP's retro-reflective targets
    (light on dark) as well as printed dark-on-light dots."""

    polarity: Literal["light", "dark", "both"] = "both"
    code_bits: Literal[0, 12, 14] = 14
    """Ring code length to decode (the AICON-compatible family of that length, unless
    ``code_family`` names one); 0 = do not read rings."""
    code_family: CodeFamilyName | None = None
    """Code family (`ivmp_core.targets.code_families`): ``aicon12``, ``aicon14``, ``cern14``
    (MMVII), or ``auto`` = decode by every family and let the run keep the one with the most
    consistent decodes (`ivmp_core.targets.family_choice`). None = ``aicon<code_bits>``."""
    min_code_margin: float = Field(default=1.0, gt=0, le=14)
    """Decision margin of a decode: the sectors another code would need misread must add up
    to this much evidence (each sector 0..1; `CodeFamily.decode`), or the ring stays uncoded."""
    channel: Channel = "luma"
    """How a colour image becomes grey (`ivmp_core.targets.grey_image.Channel`); grey images
    are used as they are."""
    min_diameter_px: float = Field(default=4.0, gt=2.0)
    """Smallest minor-axis diameter of a centre dot (fitted 0.8-1 x this: marginal)."""
    max_diameter_px: float | None = Field(default=None, gt=4.0, le=1e6)
    """Size cap: largest major-axis diameter of a centre dot. None = any target that fits the
    frame. Blobs and fitted dots above the cap are rejected and counted (``n_too_large``)."""
    search_diameter_px: float = Field(default=100.0, gt=4.0, le=1e6)
    """Largest dot of the first (finest) candidate search, whose background window is 1.5 x
    this: small enough to follow regions of different grey levels on a sheet. Larger dots are
    searched in further passes, each for dots twice as large on blocks twice as coarse, up to
    the cap or the frame's shorter side."""
    max_axis_ratio: float = Field(default=3.0, ge=1.0)
    """Elongation limit: 3 allows 70 deg incidence; merged blobs and streaks exceed it."""
    min_contrast_snr: float = Field(default=6.0, gt=0)
    """Dot-to-background contrast must exceed this many noise sigmas..."""
    min_contrast_fraction: float = Field(default=0.08, gt=0, lt=1)
    """...and this fraction of full scale (2^bits - 1 for integer images, bits from the
    maximum value; 1.0 for float images), unless the background is clean (below)."""
    min_contrast_fraction_clean: float = Field(default=0.02, gt=0, lt=1)
    min_contrast_local_snr: float = Field(default=10.0, gt=0)
    """A target below the full-scale floor, or whose fitted minor axis is 0.8-1 x
    min_diameter_px, is kept (flagged ``marginal``) when its contrast is at least
    min_contrast_fraction_clean of full scale and min_contrast_local_snr times the spread of
    the background just outside it (1.2533 x mean absolute deviation at 1.3 and 1.6 radii,
    at least the image noise), both measured with the dot's own blurred edge modelled out of
    those samples (on a 4 px dot they all lie inside its blur). Dim retro targets at steep
    incidence sit on their uniform black mask: on default full-resolution renders their
    contrast / spread is >= 12.8 for 99 % of the 4-6 px ones (median 22); dim dots printed on
    synthetic paper texture reach 8.7 (tests/ivmp_core/test_target_detection.py). On a
    background without a mask dim 4-5 px dots mostly fail."""
    min_size_vs_neighbours: float = Field(default=0.4, ge=0, lt=1)
    """A target whose semi-major axis is below this fraction of the median of its 6 nearest
    targets' is dropped (counted "unlike its neighbours"): specks, printed text. 0 = off."""
    max_elongation_vs_neighbours: float = Field(default=1.0, ge=0)
    """A target whose axis ratio exceeds its 6 nearest targets' median by more than this is
    dropped (an arc of a code ring whose dot was not found). 0 = off."""
    min_edge_width_vs_neighbours: float = Field(default=0.7, ge=0, lt=1)
    """A target whose edge width is below this fraction of the median over the image's
    targets is dropped (counted "edge unlike its neighbours"): a target's edge blur is the
    lens's and the other targets share it (rendered: 1.8-2.1 px at every dot size), while the sharp outline of a dot darkened by a flash
    hot spot inside its bright rim, or of a specular glint, is not a target's edge (on MMVII's
    panel such dots had edge widths 0.8-1.3 px among 2.3 px neighbours and centres off by
    0.17 px RMS). 0 = off."""
    border_margin_px: float = Field(default=2.0, ge=0)
    """The fitted ellipse plus one edge width must stay this far inside the image (targets
    cut by the border are dropped)."""
    max_residual_px: float = Field(default=0.3, gt=0)
    max_residual_fraction: float = Field(default=0.012, ge=0)
    """RMS edge residual limit = max_residual_px + max_residual_fraction * semi-major."""
    min_coverage: float = Field(default=0.85, gt=0, le=1)
    """Fraction of the ellipse's perimeter (angular bins) that must carry inlier edges."""
    min_inlier_fraction: float = Field(default=0.7, gt=0, le=1)
    max_edge_width_ratio: float = Field(default=1.2, gt=0)
    """Glint filter: contrast / peak gradient (edge width) over the semi-minor axis; a blob
    without a plateau (a specular glint, a Gaussian spot) has ~1.4, a target < 1."""
    max_peak_ratio: float = Field(default=1.25, gt=1)
    """Glint filter: (centre - background) / (dot - background) above this, on dots of at
    least 3 px semi-minor axis, means a peaked blob without a plateau (targets: <= 1.13)."""
    donut_level: float = Field(default=0.5, gt=0, lt=1)
    """A dot whose centre is less than this fraction of the way from background to dot level
    is flagged hollow (``is_donut``)."""
    ring: CodeRingGeometry = CodeRingGeometry()
    min_ring_confidence: float = Field(default=0.4, gt=0, le=1)
    min_ring_contrast: float = Field(default=0.4, ge=0, lt=1)
    """Every sector's mean grey level (0 = background, 1 = dot) must lie outside
    0.5 -/+ this / 2 (default: below 0.3 or above 0.7), or the ring stays uncoded: grey tape,
    a hot spot or a shadow over part of a ring. Only with ``code_family`` set; the legacy
    ``aicon<code_bits>`` reading (``code_family`` None) does not test it."""
    candidate_scale: int | None = Field(default=None, ge=1, le=8)
    """Block size of the candidate search; None = min_diameter_px / 2, clamped to 1..4."""
    edge_smoothing_px: float = Field(default=0.0, ge=0)
    """Gaussian sigma applied to each patch before the gradient. 1.0 cuts the centre error
    by a third on noisy (SNR < 50), blurred (PSF sigma >= 1 px) images but doubles it on
    targets under 8 px across, so it is off by default."""
    sigma_scale: float = Field(default=1.2, gt=0)
    """Multiplies the fit-derived centre sigma (after `noise_pool_dof`'s shrinkage): harmonics
    3-9 of the edge residuals carry a little less power than the first, which is the one that
    moves the centre. 1.2 is set on rendered demo views (`bench/centring.py`, quick and full,
    seed 0), where RMS error / sigma per dot size comes out 0.82-1.04 and the whitened error
    0.84-1.02; on MMVII's real panel (not tuned on) the adjustment's residuals, once a smooth
    per-image field is removed, give 1.12. Before pooling it was 1.3, which also made up for
    the scatter of each dot's own 8-dof estimate."""
    noise_pool_dof: float = Field(default=8.0, ge=0, le=1e6)
    """Weight (degrees of freedom) of the image's pooled edge-noise model against each dot's
    own 8-dof estimate (`ivmp_core.targets.centre_noise`); 0 = each dot's own estimate."""
    ellipse_fit: EllipseFitParams = EllipseFitParams()

    @model_validator(mode="after")
    def _check_family(self) -> ExtractionParams:
        family = self.code_family
        if family not in (None, "auto") and "code_bits" in self.model_fields_set:
            bits = code_family(family).n_bits
            if self.code_bits != bits:
                raise ValueError(
                    f"code_family {family} has {bits} bits, code_bits is {self.code_bits}"
                )
        return self

    def code_families(self) -> tuple[CodeFamily, ...]:
        """Families to decode by, the one that names ``code_id`` first (empty: no codes).

        A named family is read with all the others, so that the run can tell when another
        family fits the images far better (a wrong family forced); ``code_family = None``
        reads only ``aicon<code_bits>``, as before families existed."""
        if self.code_family is None:
            return (code_family(f"aicon{self.code_bits}"),) if self.code_bits else ()
        first = () if self.code_family == "auto" else (self.code_family,)
        names = first + tuple(n for n in FAMILY_NAMES if n not in first)
        return tuple(code_family(n) for n in names)
