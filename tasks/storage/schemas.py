"""Every Parquet table of the stage store, declared once: columns, Arrow types, units, version.

Writers cast a DataFrame to its schema (missing or extra columns are an error); readers check the
schema version and columns of what they load. Bump a table's version when its meaning changes.
Units are in the column names (`x_mm`, `u_px`, `angle_deg`, `t_ns`).

Over 400 lines by rule: every table's schema is declared once, here, and only here (the house
rule of one schema file; `docs/tables.md` is generated from it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd
import pyarrow as pa


class SchemaError(ValueError):
    """A table does not match its declared schema; the message names the table and column."""


@dataclass(frozen=True)
class Column:
    name: str
    type: pa.DataType
    description: str
    nullable: bool = False


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: int
    columns: tuple[Column, ...]
    description: str = ""
    # Extra columns are allowed only where a table is open-ended (e.g. per-device readbacks).
    allow_extra: bool = False
    _by_name: dict[str, Column] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_name", {c.name: c for c in self.columns})

    @property
    def column_names(self) -> list[str]:
        return [c.name for c in self.columns]

    def arrow_schema(self, extra: list[pa.Field] | None = None) -> pa.Schema:
        fields = [pa.field(c.name, c.type, nullable=c.nullable) for c in self.columns]
        meta = {
            b"ivmp_table": self.name.encode(),
            b"ivmp_schema_version": str(self.version).encode(),
        }
        return pa.schema(fields + (extra or []), metadata=meta)

    def to_arrow(self, df: pd.DataFrame) -> pa.Table:
        """Cast `df` to this schema, or raise SchemaError naming what is wrong."""
        missing = [c for c in self.column_names if c not in df.columns]
        if missing:
            raise SchemaError(f"table {self.name}: missing column(s) {', '.join(missing)}")
        extra_names = [c for c in df.columns if c not in self._by_name]
        if extra_names and not self.allow_extra:
            raise SchemaError(
                f"table {self.name}: undeclared column(s) {', '.join(map(str, extra_names))}"
            )
        arrays, fields = [], []
        for name in [*self.column_names, *extra_names]:
            values = df[name]
            # Float NaN stays NaN (a value: "no sigma known"); None in object columns is null.
            is_float = pd.api.types.is_float_dtype(values.dtype)
            arr = pa.array(values.to_numpy() if is_float else values, from_pandas=not is_float)
            col = self._by_name.get(name)
            if col is not None:
                if not col.nullable and arr.null_count:
                    raise SchemaError(f"table {self.name}: column {name} has null values")
                try:
                    arr = arr.cast(col.type)
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
                    raise SchemaError(
                        f"table {self.name}: column {name}: cannot cast to {col.type} ({exc})"
                    ) from None
                fields.append(pa.field(name, col.type, nullable=col.nullable))
            else:
                fields.append(pa.field(name, arr.type))
            arrays.append(arr)
        target = self.arrow_schema(fields[len(self.columns) :])
        return pa.Table.from_arrays(arrays, schema=target)

    def check(self, table: pa.Table) -> None:
        """Validate a table read from disk against this schema."""
        meta = table.schema.metadata or {}
        version = meta.get(b"ivmp_schema_version", b"?").decode()
        if version != str(self.version):
            raise SchemaError(
                f"table {self.name}: schema version {version} on disk, {self.version} expected"
            )
        for col in self.columns:
            if col.name not in table.schema.names:
                raise SchemaError(f"table {self.name}: missing column {col.name}")
            if not table.schema.field(col.name).type.equals(col.type):
                raise SchemaError(
                    f"table {self.name}: column {col.name} is {table.schema.field(col.name).type},"
                    f" {col.type} expected"
                )


def _c(name: str, type_: pa.DataType, description: str, nullable: bool = False) -> Column:
    return Column(name, type_, description, nullable)


F64, I64, STR, BOOL = pa.float64(), pa.int64(), pa.string(), pa.bool_()

POINTS3D = TableSchema(
    "points3d",
    2,  # 2: on_surface
    (
        _c("target_id", STR, "target identifier (code id or generated label)"),
        _c("x_mm", F64, "x coordinate, world frame"),
        _c("y_mm", F64, "y coordinate, world frame"),
        _c("z_mm", F64, "z coordinate, world frame"),
        _c("sx_mm", F64, "1-sigma uncertainty of x (NaN when unknown)"),
        _c("sy_mm", F64, "1-sigma uncertainty of y (NaN when unknown)"),
        _c("sz_mm", F64, "1-sigma uncertainty of z (NaN when unknown)"),
        _c("panel", STR, "panel label of a discontinuous surface", nullable=True),
        _c("on_surface", BOOL, "target enters the flatness (false: off the surface, excluded)"),
    ),
    "3D target coordinates with per-axis uncertainties",
)

POINTS3D_COVARIANCE = TableSchema(
    "points3d_covariance",
    1,
    (
        _c("target_id_a", STR, "target of the row coordinate (points3d order)"),
        _c("axis_a", STR, "'x' | 'y' | 'z' of the row coordinate"),
        _c("target_id_b", STR, "target of the column coordinate"),
        _c("axis_b", STR, "'x' | 'y' | 'z' of the column coordinate"),
        _c("cov_mm2", F64, "covariance of the two coordinates"),
    ),
    "full 3N x 3N covariance of the panel points, upper triangle incl. diagonal, long form",
)

# The adjustment's covariance in its factored form (`ivmp_core.photogrammetry.factored_covariance`):
# O(N) rows, read back by `tasks.storage.covariance_table.read_points_covariance`.
POINTS3D_COVARIANCE_BLOCKS = TableSchema(
    "points3d_covariance_blocks",
    1,
    (
        _c("target_id", STR, "panel target (points3d order)"),
        _c("cov_xx_mm2", F64, "marginal covariance xx"),
        _c("cov_xy_mm2", F64, "marginal covariance xy"),
        _c("cov_xz_mm2", F64, "marginal covariance xz"),
        _c("cov_yy_mm2", F64, "marginal covariance yy"),
        _c("cov_yz_mm2", F64, "marginal covariance yz"),
        _c("cov_zz_mm2", F64, "marginal covariance zz"),
    ),
    "per-point 3 x 3 marginal covariance of the panel points",
)

POINTS3D_COVARIANCE_FACTOR = TableSchema(
    "points3d_covariance_factor",
    1,
    (
        _c(
            "part",
            STR,
            "shape | output | point_factor | coupling | camera_factor | lowrank | "
            "transform_a | transform_b | post",
        ),
        _c(
            "row",
            I64,
            "3 x network point + axis (camera row for camera_factor; network point "
            "for output; the row count for shape)",
        ),
        _c("col", I64, "column (output position for output; the column count for shape)"),
        _c("value", F64, "entry: mm per unit draw on point rows (shape: 0)"),
        _c(
            "target_id",
            STR,
            "output target (output rows) or the part's name (shape rows)",
            nullable=True,
        ),
    ),
    "factored covariance of the panel points: nonzero entries of each factor, long form",
)

DEVIATIONS = TableSchema(
    "deviations",
    1,
    (
        _c("target_id", STR, "target identifier"),
        _c("dev_mm", F64, "signed distance to the minimum-zone mid plane"),
        _c("lsq_dev_mm", F64, "signed distance to the least-squares plane"),
        _c("panel", STR, "panel label", nullable=True),
        _c(
            "panel_dev_mm",
            F64,
            "signed distance to the panel's own minimum-zone mid plane",
            nullable=True,
        ),
        _c("is_contact", BOOL, "point is in the minimum-zone certificate (touches a zone plane)"),
    ),
    "per-point deviations from the reference planes",
)

FLATNESS_SUMMARY = TableSchema(
    "flatness_summary",
    1,
    (
        _c("scope", STR, "'all' or a panel label"),
        _c("method", STR, "exact | lsq | de-pso | lp"),
        _c("flatness_mm", F64, "flatness by that method"),
        _c("gap_to_exact_mm", F64, "flatness minus the exact minimum zone"),
        _c("n_points", I64, "points evaluated"),
        _c("nx", F64, "reference-plane unit normal x"),
        _c("ny", F64, "reference-plane unit normal y"),
        _c("nz", F64, "reference-plane unit normal z"),
        _c("seconds", F64, "compute time", nullable=True),
    ),
    "one row per scope and method",
)

FLATNESS_UNCERTAINTY = TableSchema(
    "flatness_uncertainty",
    2,
    (
        _c("scope", STR, "'all' or a panel label"),
        _c("method", STR, "exact (minimum zone) | lsq (peak-to-valley)"),
        _c("flatness_mm", F64, "figure of the measured points"),
        _c("u_mm", F64, "standard uncertainty of the corrected estimate (u_mc, u_bias combined)"),
        _c("u_mc_mm", F64, "standard deviation of the Monte Carlo draws"),
        _c("u_bias_mm", F64, "standard uncertainty of the bias correction"),
        _c("mc_mean_mm", F64, "mean of the draws"),
        _c("mc_bias_mm", F64, "mc_mean_mm - flatness_mm"),
        _c("bias_mm", F64, "estimated noise bias of flatness_mm (see flatness.uncertainty)"),
        _c("corrected_mm", F64, "bias-corrected estimate (flatness_mm - bias_mm, >= 0)"),
        _c("ci95_low_mm", F64, "bias-corrected 95 % coverage interval, low end"),
        _c("ci95_high_mm", F64, "bias-corrected 95 % coverage interval, high end"),
        _c("mc_low_mm", F64, "2.5 % quantile of the draws (GUM S1 interval, not corrected)"),
        _c("mc_high_mm", F64, "97.5 % quantile of the draws"),
        _c("draws", I64, "Monte Carlo trials"),
        _c("source", STR, "covariance (full, from the adjustment) | sigmas (independent)"),
        # 2: the noise-dominated interval rule and the Monte Carlo standard errors (issue 21).
        _c("noise_dominated", BOOL, "interval [0, max(high, F + 2u)]: noise hides the surface"),
        _c("se_corrected_mm", F64, "Monte Carlo standard error of corrected_mm (inf: < 500 draws)"),
        _c("se_u_mm", F64, "Monte Carlo standard error of u_mm"),
        _c("se_low_mm", F64, "Monte Carlo standard error of ci95_low_mm"),
        _c("se_high_mm", F64, "Monte Carlo standard error of ci95_high_mm"),
    ),
    "Monte Carlo uncertainty of the flatness figures (GUM Supplement 1), per scope and method",
)

CONVERGENCE = TableSchema(
    "convergence",
    1,
    (
        _c("generation", I64, "DE-PSO generation (0 = initial population)"),
        _c("best_flatness_mm", F64, "best flatness found so far"),
        _c("gap_to_exact_mm", F64, "best minus the exact minimum zone"),
    ),
    "DE-PSO convergence history",
)

SWEEP_RESULTS = TableSchema(
    "sweep_results",
    1,
    (
        _c("setting", I64, "row number of the grid setting"),
        _c("population", I64, "DE-PSO population"),
        _c("generations", I64, "DE-PSO generation limit"),
        _c("F", F64, "mutation factor"),
        _c("CR", F64, "crossover rate"),
        _c("w", F64, "PSO inertia weight"),
        _c("c1", F64, "PSO cognitive constant"),
        _c("c2", F64, "PSO social constant"),
        _c("seed", I64, "random seed"),
        _c("de_pso_flatness_mm", F64, "DE-PSO flatness"),
        _c("exact_flatness_mm", F64, "exact minimum zone"),
        _c("error_mm", F64, "DE-PSO minus exact"),
        _c("iterations", I64, "generations run"),
        _c("seconds", F64, "DE-PSO compute time"),
    ),
    "one row per DE-PSO parameter setting",
)

IMAGES = TableSchema(
    "images",
    1,
    (
        _c("image_id", STR, "image identifier, unique in the acquisition"),
        _c("station_id", I64, "planned station (-1 for replayed images without a plan)"),
        _c("camera", STR, "'main' or 'assistant'"),
        _c("path", STR, "image file, relative to the stage directory"),
        _c("sha256", STR, "sha256 of the image file"),
        _c("width_px", I64, "image width"),
        _c("height_px", I64, "image height"),
        _c("bit_depth", I64, "bits per pixel sample (8 or 16)"),
    ),
    "index of the acquired images; device readbacks and timestamps as extra columns",
    allow_extra=True,
)

OBSERVATIONS = TableSchema(
    "observations",
    1,
    (
        _c("image_id", STR, "image the target was found in"),
        _c("u_px", F64, "ellipse centre, px (centre of the first pixel = 0, 0; u right)"),
        _c("v_px", F64, "ellipse centre, px (v down)"),
        _c("semi_major_px", F64, "ellipse semi-major axis"),
        _c("semi_minor_px", F64, "ellipse semi-minor axis"),
        _c("angle_deg", F64, "major axis angle from +u towards +v, [0, 180)"),
        _c("code_id", I64, "decoded ring-code ID; null = uncoded or unreadable", nullable=True),
        _c("sigma_px", F64, "1-sigma centre uncertainty per axis"),
        _c("cov_uu_px2", F64, "centre covariance uu"),
        _c("cov_uv_px2", F64, "centre covariance uv"),
        _c("cov_vv_px2", F64, "centre covariance vv"),
        _c("quality", F64, "edge coverage x inlier fraction, 0..1"),
        _c("contrast", F64, "target minus background, grey levels"),
        _c("snr", F64, "contrast over noise sigma"),
        _c("residual_px", F64, "rms geometric residual of the edge fit"),
        _c("edge_width_px", F64, "blur width of the edge"),
        _c("peak_ratio", F64, "centre level over plateau level (glints peak)"),
        _c("n_edge_points", I64, "edge points used in the fit"),
        _c("polarity", STR, "'light' (on dark) or 'dark' (on light)"),
        _c("is_donut", BOOL, "hollow dot"),
        _c("has_ring", BOOL, "a code ring was seen around the target"),
        _c("ring_confidence", F64, "code-ring read confidence (NaN without ring)"),
        _c("saturated", BOOL, "target pixels reach full scale"),
        _c(
            "marginal",
            BOOL,
            "weak evidence (contrast below the full-scale floor or dot under the minimum size),"
            " accepted on a clean background; sigma_px still from the fit",
        ),
    ),
    "target observations, one row per target per image",
)

EXTRACTION_STATUS = TableSchema(
    "extraction_status",
    3,
    (
        _c("image_id", STR, "image identifier"),
        _c("n_targets", I64, "targets found"),
        _c("n_coded", I64, "targets with a decoded code ID"),
        _c(
            "grey_conversion",
            STR,
            "how the image became grey: none, luma BT.601, or one colour channel",
            nullable=True,
        ),
        _c("n_too_large", I64, "blobs and dots rejected by the extract.max_diameter_px cap"),
        _c("error", STR, "why the image could not be processed (null = processed)", nullable=True),
        _c("seconds", F64, "extraction wall time (images run concurrently)"),
        _c("cpu_seconds", F64, "extraction CPU time of the image's thread"),
        _c("n_uncoded", I64, "targets without a code number (uncoded dots, unread rings)"),
        _c(
            "code_family",
            STR,
            "code family whose numbers code_id holds (the run's choice; null: none read)",
            nullable=True,
        ),
        _c(
            "rejected",
            STR,
            "measured blobs rejected, JSON {reason: count}",
            nullable=True,
        ),
        _c(
            "uncoded_reasons",
            STR,
            "rings seen but left uncoded by the image's own read, JSON {reason: count}",
            nullable=True,
        ),
    ),
    "one row per image: what extraction did with it",
)

STATIONS = TableSchema(
    "stations",
    2,
    (
        _c("station_id", I64, "station number, in route order"),
        _c("stop_id", I64, "AGV stop the station belongs to"),
        _c("attitude", STR, "'horizontal' or 'vertical' detection attitude"),
        _c("look", STR, "'+x' or '-x': which way the optical axis is turned"),
        _c("agv_x_mm", F64, "AGV position x, world frame"),
        _c("agv_y_mm", F64, "AGV position y, world frame"),
        _c("agv_heading_deg", F64, "AGV heading"),
        _c("lift_mm", F64, "lifting-slide height"),
        _c("yaw_deg", F64, "rotating platform yaw"),
        _c("pitch_deg", F64, "rotating platform pitch"),
        _c("roll_deg", F64, "rotating platform roll"),
        _c("travel_mm", F64, "AGV travel from the previous station"),
        _c("move_s", F64, "predicted motion + settling time from the previous station"),
        _c("n_main", I64, "targets predicted visible in the main camera"),
        _c("n_assistant", I64, "targets predicted visible in the assistant camera"),
        _c("reason", STR, "why the station is in the plan (paper's plan, or the design move)"),
    ),
    "planned stations in route order",
    allow_extra=True,
)

PLAN_IMAGES = TableSchema(
    "plan_images",
    1,
    (
        _c("image_id", STR, "s<station>_<camera>"),
        _c("station_id", I64, "station"),
        _c("camera", STR, "'main' or 'assistant'"),
        _c("n_targets", I64, "targets predicted visible"),
        _c("n_coded", I64, "coded targets predicted visible"),
    ),
    "the planned images",
)

PREDICTED_POINTS = TableSchema(
    "predicted_points",
    1,
    (
        _c("target_id", STR, "panel target"),
        _c("x_mm", F64, "design position x, antenna datum (along the panel)"),
        _c("y_mm", F64, "design position y, antenna datum (across the panel)"),
        _c("sx_mm", F64, "predicted 1-sigma x, antenna datum"),
        _c("sy_mm", F64, "predicted 1-sigma y, antenna datum"),
        _c("sz_mm", F64, "predicted 1-sigma z (panel normal), antenna datum"),
        _c("mode_mm", F64, "the weakest mode's 1-sigma normal displacement (plane removed)"),
        _c("n_obs", I64, "predicted observations of the target"),
    ),
    "predicted precision per panel target before any image (network design)",
)

COVERAGE = TableSchema(
    "coverage",
    1,
    (
        _c("target_id", STR, "target"),
        _c("kind", STR, "'panel' or 'bar'"),
        _c("n_images", I64, "images predicted to see it"),
        _c("n_stations", I64, "stations predicted to see it"),
        _c("n_stops", I64, "AGV stops predicted to see it"),
        _c("best_angle_deg", F64, "largest intersection angle between two of its rays"),
        _c("min_incidence_deg", F64, "smallest angle between a ray and the target normal"),
        _c("covered", BOOL, "meets the plan's coverage requirement"),
    ),
    "predicted coverage per target",
)

TRUTH_TARGETS = TableSchema(
    "truth_targets",
    1,
    (
        _c("target_id", STR, "target"),
        _c("x_mm", F64, "designed + deformed centre x, world frame"),
        _c("y_mm", F64, "designed + deformed centre y, world frame"),
        _c("z_mm", F64, "designed + deformed centre z, world frame"),
    ),
    "simulated truth: panel target centres (contract 3)",
)

TRUTH_SCALE_BARS = TableSchema(
    "truth_scale_bars",
    1,
    (
        _c("bar_id", I64, "scale bar"),
        _c("target_id_a", STR, "end target A"),
        _c("target_id_b", STR, "end target B"),
        _c("length_mm", F64, "true distance between the end-target centres"),
        _c("certified_length_mm", F64, "length on the certificate"),
    ),
    "simulated truth: scale bars",
)

TRUTH_POSES = TableSchema(
    "truth_poses",
    1,
    (
        _c("image_id", STR, "image"),
        _c("station_id", I64, "station"),
        _c("camera", STR, "'main' or 'assistant'"),
        _c("qw", F64, "cam_from_world rotation quaternion w (COLMAP convention)"),
        _c("qx", F64, "quaternion x"),
        _c("qy", F64, "quaternion y"),
        _c("qz", F64, "quaternion z"),
        _c("tx_mm", F64, "cam_from_world translation x"),
        _c("ty_mm", F64, "cam_from_world translation y"),
        _c("tz_mm", F64, "cam_from_world translation z"),
    ),
    "simulated truth: the achieved camera pose of every image; true device poses as extra columns",
    allow_extra=True,
)

TRUTH_IMAGE_POINTS = TableSchema(
    "truth_image_points",
    1,
    (
        _c("image_id", STR, "image"),
        _c("target_id", STR, "target"),
        _c("u_px", F64, "image of the target's 3D centre (distorted), px"),
        _c("v_px", F64, "image of the target's 3D centre (distorted), px"),
        _c("ue_px", F64, "image of the centre of the projected ellipse, px"),
        _c("ve_px", F64, "image of the centre of the projected ellipse, px"),
    ),
    "simulated truth: projected target centres per image (more geometry as extra columns)",
    allow_extra=True,
)

DEVICE_LOG = TableSchema(
    "device_log",
    1,
    (
        _c("t_ns", I64, "host time the exchange started"),
        _c("bus", STR, "serial bus"),
        _c("device", STR, "device name"),
        _c("unit", I64, "Modbus unit id"),
        _c("function_code", I64, "Modbus function code"),
        _c("address", I64, "first register or coil"),
        _c("count", I64, "registers or coils"),
        _c("attempt", I64, "attempt number (retries count up)"),
        _c("request_hex", STR, "request frame"),
        _c("response_hex", STR, "response frame ('' when none)"),
        _c("duration_ns", I64, "exchange time"),
        _c(
            "outcome",
            STR,
            "ok, late, timeout, crc_error, wrong_unit, mismatch, busy, exception_NN, ...",
        ),
    ),
    "every device exchange of the acquisition, timed",
)

# -- photogrammetry stages (calibrate, reconstruct, adjust): written by tasks/{calibrate,
# reconstruct,adjust}.py; the core may add columns (allow_extra) without a schema change here.
_POSE_COLUMNS = (
    _c("qw", F64, "rig_from_world rotation quaternion w (COLMAP convention; NaN if unregistered)"),
    _c("qx", F64, "quaternion x"),
    _c("qy", F64, "quaternion y"),
    _c("qz", F64, "quaternion z"),
    _c("tx_mm", F64, "rig_from_world translation x"),
    _c("ty_mm", F64, "rig_from_world translation y"),
    _c("tz_mm", F64, "rig_from_world translation z"),
)

CALIBRATION_QUALITY = TableSchema(
    "calibration_quality",
    1,
    (
        _c("camera", STR, "'main', 'assistant' or 'rig'"),
        _c(
            "parameter", STR, "fx, fy, cx, cy, k1..k3, rx/ry/rz (rotation vector), tx..tz, rms, ..."
        ),
        _c("value", F64, "calibrated value"),
        _c("sigma", F64, "1-sigma (NaN where not defined, 0 where held fixed)"),
        _c("unit", STR, "px, 1, deg, mm"),
    ),
    "the processing rig's parameters with their standard deviations and the fit quality",
)

CALIBRATION_VIEWS = TableSchema(
    "calibration_views",
    1,
    (
        _c("view", I64, "plate presentation (pair) number"),
        _c("distance_mm", F64, "plate centre from the main camera (NaN for a calibration file)"),
        _c("tilt_deg", F64, "plate normal against the viewing ray (NaN for a calibration file)"),
        _c("main_points", I64, "plate dots found in the main image"),
        _c("assistant_points", I64, "plate dots found in the assistant image"),
        _c("used", BOOL, "the pair entered the stereo calibration"),
        _c("reason", STR, "why the pair was not used", nullable=True),
        _c("main_rms_px", F64, "reprojection RMS of the pair in the main camera (NaN if unused)"),
        _c("assistant_rms_px", F64, "reprojection RMS in the assistant camera (NaN if unused)"),
    ),
    "one row per calibration image pair",
)

RECON_POSES = TableSchema(
    "recon_poses",
    1,
    (
        _c("station_id", I64, "station (one rig frame)"),
        _c("registered", BOOL, "the station was registered"),
        _c("method", STR, "how: 'stereo' (first station), 'gp3p', ... or '' if not registered"),
        _c("reason", STR, "why a station was not registered", nullable=True),
        _c("n_inliers", I64, "inlier correspondences of the registration"),
        *_POSE_COLUMNS,
    ),
    "initial station poses of the reconstruction (rig = main camera frame)",
    allow_extra=True,
)

TRACKS = TableSchema(
    "tracks",
    1,
    (
        _c("obs_index", I64, "row of the observation in the extract stage's observations"),
        _c("image_id", STR, "image"),
        _c("target_id", STR, "target label: code as decimal string, or 'u0001'..."),
        _c("how", STR, "'code', 'epipolar' or 'projection': how the correspondence was found"),
        _c("residual_px", F64, "reprojection residual in the initial reconstruction"),
    ),
    "observation -> target correspondences",
    allow_extra=True,
)

RECON_POINTS = TableSchema(
    "recon_points",
    1,
    (
        _c("target_id", STR, "target label"),
        _c("x_mm", F64, "initial x, reconstruction frame"),
        _c("y_mm", F64, "initial y"),
        _c("z_mm", F64, "initial z"),
        _c("n_obs", I64, "observations in the track"),
        _c("coded", BOOL, "coded target"),
    ),
    "initial 3D target positions",
    allow_extra=True,
)

MATCH_LOG = TableSchema(
    "match_log",
    1,
    (
        _c("image_id", STR, "image"),
        _c("obs_index", I64, "observation row"),
        _c("candidate_target_ids", STR, "candidate target labels, comma separated ('' = none)"),
        _c("candidate_obs_index", STR, "candidate observation rows, comma separated"),
        _c("reason", STR, "ambiguous / no match / ..."),
    ),
    "observations left without a target (ambiguous, no match, unregistered image), with why",
    allow_extra=True,
)

SCALE_BARS = TableSchema(
    "scale_bars",
    2,  # 2: length_sigma_mm, residual_z
    (
        _c("bar_id", I64, "scale bar (certificate)"),
        _c("target_id_a", STR, "end target A"),
        _c("target_id_b", STR, "end target B"),
        _c("length_mm", F64, "measured distance between the end-target centres (NaN if unseen)"),
        _c("certified_length_mm", F64, "length on the certificate"),
        _c("residual_mm", F64, "measured minus certified"),
        _c("limit_mm", F64, "QA gate on |residual| (default L/50,000 + 5 um)"),
        _c("passed", BOOL, "|residual| within the limit"),
        _c("length_sigma_mm", F64, "sigma of the measured length from the network (NaN: none)"),
        _c("residual_z", F64, "residual / sigma and certificate in quadrature (NaN: none)"),
    ),
    "scale-bar check (contract 3)",
    allow_extra=True,
)

RESIDUALS = TableSchema(
    "residuals",
    2,
    (
        _c("obs_index", I64, "observation row"),
        _c("image_id", STR, "image"),
        _c("target_id", STR, "target label"),
        _c("du_px", F64, "observed minus projected u"),
        _c("dv_px", F64, "observed minus projected v"),
        _c("residual_px", F64, "residual length"),
        _c("sigma_px", F64, "a-priori 1-sigma of the observation"),
        _c("used", BOOL, "the observation is in the final adjustment"),
        _c(
            "eccentricity_du_px",
            F64,
            "perspective eccentricity subtracted from the measured u (NaN: rejected)",
        ),
        _c("eccentricity_dv_px", F64, "the same for v"),
    ),
    "per-observation residuals of the final bundle adjustment",
    allow_extra=True,
)

REJECTED_OBSERVATIONS = TableSchema(
    "rejected_observations",
    1,
    (
        _c("obs_index", I64, "observation row"),
        _c("image_id", STR, "image"),
        _c("target_id", STR, "target label"),
        _c("u_px", F64, "observed u"),
        _c("v_px", F64, "observed v"),
        _c("residual_px", F64, "residual when rejected"),
        _c("sigma_px", F64, "a-priori 1-sigma"),
        _c("iteration", I64, "rejection iteration"),
        _c("reason", STR, "why it was rejected"),
    ),
    "observations rejected as outliers, with the reason",
    allow_extra=True,
)

ADJUSTED_POSES = TableSchema(
    "adjusted_poses",
    1,
    (_c("station_id", I64, "station"), *_POSE_COLUMNS),
    "adjusted station poses, rig_from_world in the antenna datum",
    allow_extra=True,
)

QA = TableSchema(
    "qa",
    1,
    (
        _c("gate", STR, "QA gate"),
        _c("value", F64, "measured value"),
        _c("limit", F64, "limit"),
        _c("unit", STR, "unit of value and limit"),
        _c("passed", BOOL, "the gate passed"),
        _c("detail", STR, "explanation", nullable=True),
    ),
    "quality gates of the bundle adjustment",
)

TABLES: dict[str, TableSchema] = {
    s.name: s
    for s in (
        POINTS3D,
        POINTS3D_COVARIANCE,
        POINTS3D_COVARIANCE_BLOCKS,
        POINTS3D_COVARIANCE_FACTOR,
        DEVIATIONS,
        FLATNESS_SUMMARY,
        FLATNESS_UNCERTAINTY,
        CONVERGENCE,
        SWEEP_RESULTS,
        IMAGES,
        OBSERVATIONS,
        EXTRACTION_STATUS,
        CALIBRATION_QUALITY,
        CALIBRATION_VIEWS,
        RECON_POSES,
        TRACKS,
        RECON_POINTS,
        MATCH_LOG,
        SCALE_BARS,
        RESIDUALS,
        REJECTED_OBSERVATIONS,
        ADJUSTED_POSES,
        QA,
    )
}

# -- imported target networks (`ivmp network`, AICON projects) -----------------------------------
NETWORK_IMAGE_POINTS = TableSchema(
    "network_image_points",
    1,
    (
        _c("image_id", I64, "image number of the imported project"),
        _c("point_id", I64, "object point number (the target_id of points3d)"),
        _c("camera_id", I64, "camera number (the .ior's)"),
        _c("x_mm", F64, "measured image x, mm in the image plane (x right, sensor centre)"),
        _c("y_mm", F64, "measured image y, mm in the image plane (y up)"),
        _c("line", I64, "line of the imported file"),
    ),
    "active measured image points of an imported network",
)

NETWORK_DISTANCES = TableSchema(
    "network_distances",
    1,
    (
        _c("distance_id", I64, "distance number of the imported file"),
        _c("label", STR, "its name"),
        _c("point_a", I64, "first point number"),
        _c("point_b", I64, "second point number"),
        _c("length_mm", F64, "nominal length (observation)"),
        _c("sigma_mm", F64, "its a-priori sigma"),
        _c("adjusted_mm", F64, "adjusted length (NaN before the adjustment)"),
        _c("line", I64, "line of the imported file"),
    ),
    "distance observations (scale bars) of a network",
)

NETWORK_INTERIOR = TableSchema(
    "network_interior",
    1,
    (
        _c("camera_id", I64, "camera number"),
        _c("parameter", STR, "c, xh, yh, a1..a3, b1, b2, c1, c2, r0, sensor_width, ..."),
        _c("value", F64, "value in AICON units (mm, mm^-2, mm^-4, mm^-6, mm^-1, 1, px)"),
        _c("sigma", F64, "adjusted 1-sigma (NaN: fixed or not adjusted)"),
        _c("free", BOOL, "adjusted (True) or fixed"),
    ),
    "photogrammetric camera (AICON .ior), one row per parameter",
)

NETWORK_POSES = TableSchema(
    "network_poses",
    1,
    (
        _c("image_id", I64, "image number"),
        _c("x0_mm", F64, "projection centre X"),
        _c("y0_mm", F64, "projection centre Y"),
        _c("z0_mm", F64, "projection centre Z"),
        _c("omega_deg", F64, "omega (AICON omega-phi-kappa)"),
        _c("phi_deg", F64, "phi"),
        _c("kappa_deg", F64, "kappa"),
        _c("s_x0_mm", F64, "1-sigma of X0 (NaN before the adjustment)"),
        _c("s_y0_mm", F64, "1-sigma of Y0"),
        _c("s_z0_mm", F64, "1-sigma of Z0"),
        _c("oriented", BOOL, "False: left out"),
        _c("note", STR, "why it was left out ('' when oriented)"),
    ),
    "exterior orientation of each image of a network",
)

NETWORK_RESIDUALS = TableSchema(
    "network_residuals",
    1,
    (
        _c("image_id", I64, "image number"),
        _c("point_id", I64, "point number"),
        _c("vx_mm", F64, "residual x, computed - measured"),
        _c("vy_mm", F64, "residual y"),
        _c("test_x", F64, "standardised residual |v| / (s0 sqrt(r)) (NaN: not computed)"),
        _c("test_y", F64, "standardised residual y"),
        _c("used", BOOL, "False: rejected as an outlier"),
    ),
    "image residuals of the free-network adjustment",
)

TABLES.update(
    {
        s.name: s
        for s in (
            NETWORK_IMAGE_POINTS,
            NETWORK_DISTANCES,
            NETWORK_INTERIOR,
            NETWORK_POSES,
            NETWORK_RESIDUALS,
        )
    }
)
