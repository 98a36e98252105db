"""Manifest tables: explicit pyarrow schemas with a schema version.

Strings that repeat (subject, dataset, level, side, split, stage) are
dictionary-encoded, so they come back from pandas as categoricals. Points are
fixed-size lists of three float64 in world RAS+ mm.
"""

from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = "2"  # 2: split columns, episodes and splits tables

_cat = pa.dictionary(pa.int32(), pa.string())
_xyz = pa.list_(pa.float64(), 3)


def _schema(name: str, fields: list[tuple[str, pa.DataType]], doc: str) -> pa.Schema:
    return pa.schema(
        fields, metadata={"xspine.table": name, "xspine.schema_version": SCHEMA_VERSION, "xspine.doc": doc}
    )


SCHEMAS: dict[str, pa.Schema] = {
    "subjects": _schema(
        "subjects",
        [
            ("subject", _cat),
            ("dataset", _cat),
            ("key", pa.string()),
            ("source", pa.string()),  # "phantom:..." URI or "file"
            ("ct_digest", pa.string()),
            ("seg_digest", pa.string()),
            ("label_map", _cat),
            ("label_map_source", pa.string()),
            ("source_shape", pa.list_(pa.int32(), 3)),
            ("source_spacing_mm", _xyz),
            ("source_orientation", pa.string()),  # axis codes of the input, e.g. "LPS"
            ("shape", pa.list_(pa.int32(), 3)),
            ("spacing_mm", pa.float64()),
            ("origin_mm", _xyz),
            ("levels", pa.list_(pa.string())),
            ("n_vertebrae", pa.int32()),
            ("tags", pa.string()),
            ("notes", pa.string()),  # levels skipped and why
            ("stale", pa.bool_()),  # kept from an earlier build because this one failed for the subject
        ],
        "one row per imported subject (stage import)",
    ),
    "vertebrae": _schema(
        "vertebrae",
        [
            ("subject", _cat),
            ("dataset", _cat),
            ("level", _cat),
            ("label", pa.int32()),  # TotalSegmentator v2 id
            ("key", pa.string()),  # the subject store holding its mesh
            ("centroid_mm", _xyz),
            ("bbox_min_mm", _xyz),
            ("bbox_max_mm", _xyz),
            ("volume_ml", pa.float64()),  # mask voxels x voxel volume
            ("mesh_volume_ml", pa.float64()),
            ("mesh_area_mm2", pa.float64()),
            ("n_vertices", pa.int32()),
            ("n_faces", pa.int32()),
            ("watertight", pa.bool_()),
            ("truncated", pa.bool_()),  # mask touches the input image's border
            ("dropped_fragment_ml", pa.float64()),  # mask outside its largest component
            ("stale", pa.bool_()),  # kept from an earlier build because this one failed for the subject
        ],
        "one row per imported vertebra, T1-L5 (stage import)",
    ),
    "ssm": _schema(
        "ssm",
        [
            ("level", _cat),
            ("key", pa.string()),
            ("atlas", pa.string()),  # "phantom" or the atlas CSV
            ("n_members", pa.int32()),
            ("members", pa.list_(pa.string())),
            ("n_modes", pa.int32()),
            ("mode_stdev_mm", pa.list_(pa.float64())),  # RMS vertex displacement at 1 sd, per mode
            ("template_vertices", pa.int32()),
            ("registration_rmse_mm", pa.float64()),  # template -> member, mean over members
            ("registration_rmse_max_mm", pa.float64()),
            ("notes", pa.string()),  # atlas members left out and why
            ("stale", pa.bool_()),
        ],
        "one row per level's statistical shape model (stage ssm)",
    ),
    "trajectories": _schema(
        "trajectories",
        [
            ("subject", _cat),
            ("dataset", _cat),
            ("level", _cat),
            ("side", _cat),  # left | right (patient)
            ("trajectory", pa.string()),  # id: subject/level/side
            ("key", pa.string()),  # the plan object
            ("import_key", pa.string()),
            ("ssm_key", pa.string()),
            ("accepted", pa.bool_()),
            ("reason", pa.string()),  # why not accepted ("" when accepted)
            ("entry_mm", _xyz),  # on the bone surface
            ("target_mm", _xyz),
            ("direction", _xyz),  # unit, entry -> target
            ("length_mm", pa.float64()),
            ("mean_wall_mm", pa.float64()),  # clearance of the axis, from full docking to the target
            ("min_wall_mm", pa.float64()),
            ("dock_depth_mm", pa.float64()),  # entry -> where the 2 mm cylinder is fully in the bone
            ("breach", pa.bool_()),  # the cylinder touches the surface after docking (python-fcl)
            ("ssm_rmse_mm", pa.float64()),  # surface fit error of the level's SSM
            ("n_candidates", pa.int32()),
            ("n_valid", pa.int32()),  # candidates that passed the screen
            ("offset_mm", pa.float64()),  # chosen entry offset from the propagated one
            ("tilt_deg", pa.float64()),
            ("transverse_deg", pa.float64()),  # medial angle in the vertebra frame
            ("sagittal_deg", pa.float64()),  # caudal angle in the vertebra frame
            ("reference_entry_mm", _xyz),  # propagated from the atlas, before the search
            ("reference_target_mm", _xyz),
            ("isthmus_found", pa.bool_()),
            ("isthmus_centre_mm", _xyz),
            ("isthmus_normal", _xyz),  # plane normal (the trajectory direction)
            ("isthmus_width_mm", pa.float64()),  # mediolateral
            ("isthmus_height_mm", pa.float64()),
            ("isthmus_area_mm2", pa.float64()),
            ("stale", pa.bool_()),
        ],
        "one row per pedicle, accepted or not (stage plan)",
    ),
    "episodes": _schema(
        "episodes",
        [
            ("episode", pa.string()),  # id: subject/level/side/repeat
            ("subject", _cat),
            ("dataset", _cat),
            ("level", _cat),
            ("side", _cat),
            ("trajectory", pa.string()),
            ("repeat", pa.int32()),
            ("seed", pa.uint64()),  # of the episode's generator (from its key)
            ("steps", pa.int32()),  # T
            ("image_px", pa.int32()),
            ("views", pa.string()),  # comma-separated, the order of images' second axis
            ("key", pa.string()),  # the episode object
            ("plan_key", pa.string()),
            ("import_key", pa.string()),
            ("split", _cat),
            ("init", _cat),  # random | center
            ("init_distance_mm", pa.float64()),  # start tip -> planned entry
            ("init_angle_deg", pa.float64()),  # start shaft vs planned axis
            ("n_navigation", pa.int32()),  # moves per phase
            ("n_orientation", pa.int32()),
            ("n_insertion", pa.int32()),
            ("ap_axis", _xyz),  # view offsets: rotation axis (unit), angle, isocentre shift (mm)
            ("ap_angle_deg", pa.float64()),
            ("ap_shift_mm", _xyz),
            ("lat_axis", _xyz),
            ("lat_angle_deg", pa.float64()),
            ("lat_shift_mm", _xyz),
            ("stale", pa.bool_()),
        ],
        "one row per episode (stage episodes)",
    ),
    "splits": _schema(
        "splits",
        [
            ("unit", pa.string()),  # what is split: a subject, or an episode id
            ("subject", _cat),
            ("dataset", _cat),
            ("split", _cat),  # train | val | test
            ("draw", pa.float64()),  # u in [0, 1) from sha256(salt/unit)
            ("by", _cat),  # subject | episode
            ("salt", pa.string()),
            ("stale", pa.bool_()),
        ],
        "one row per subject (or episode): its split (stage splits)",
    ),
}
for _name in ("subjects", "vertebrae", "trajectories"):  # every per-subject table carries the split
    SCHEMAS[_name] = _schema(
        _name,
        [*zip(SCHEMAS[_name].names, SCHEMAS[_name].types)][:-1] + [("split", _cat), ("stale", pa.bool_())],
        SCHEMAS[_name].metadata[b"xspine.doc"].decode(),
    )


def to_table(name: str, rows: list[dict]) -> pa.Table:
    """Rows (dicts) -> a table of the named schema; unknown or missing columns are errors."""
    schema = SCHEMAS[name]
    for r in rows:
        extra = set(r) - set(schema.names)
        missing = set(schema.names) - set(r)
        if extra or missing:
            raise ValueError(
                f"Expected the columns of table {name!r}. Got extra {sorted(extra)}, missing {sorted(missing)} instead."
            )
    cols = {f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in schema}
    return pa.table(cols, schema=schema)
