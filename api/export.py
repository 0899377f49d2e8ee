"""Exports of the stored map data with their CRS: CSV, GeoJSON (RFC 7946), DXF and GeoPackage.

Input: stored points in id order, digitised features (service/store.py) and the model CRS
(service/crs.py `ModelCrs`). Coordinates are model metres (X east, Y north, Z up) in that CRS,
as stored, except GeoJSON with a georeferenced CRS (WGS 84 longitude / latitude, RFC 7946).

Runs: consecutive points (by id) recorded in the same contour or profile mode with the same
label and orientation become one polyline ("run"), so a contour traced at 120 m under label
"c120" is one line, a profile another. A run's id is the id of its first point (stable while
the run grows). Points of the other modes are points only.

- CSV: the store's columns plus `crs`; text cells that begin with = + - @ tab or CR get a
  leading apostrophe (OWASP CSV injection rule); numbers are written as numbers; `sensitivity`
  is its JSON object as the store keeps it ({"xl_mm":[dX,dY,dZ],...}; empty when unknown).
- GeoJSON: see `to_geojson`.
- DXF (R2010, ezdxf): a layer per feature code (the configured DXF layer), per contour height
  (`CONTOUR_<z>`) and per profile label; POINTs with a TEXT label beside them and the label /
  code / id as XDATA (application `DSPLOTTER`); 3-D polylines for runs and digitised lines,
  closed ones for polygons; `$EXTMIN` / `$EXTMAX` are the data's extent; `$INSUNITS` metres;
  the first lines are 999 comments naming the CRS.
- GeoPackage (GDAL through pyogrio): layers points, contours (LineString Z, `height_m`),
  profiles (LineString Z), features (Point / LineString / Polygon Z); the CRS goes in
  gpkg_spatial_ref_sys; "local" uses the undefined Cartesian SRS (srs_id -1). Points carry
  their precision: `ground_m_per_um` and `sensitivity` (the JSON object of the store), null
  where unknown; DXF points carry `ground_m_per_um=` in their XDATA.
"""

from __future__ import annotations

import csv
import io
import json
import struct
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.columns import COORD_COLUMNS, POINT_COLUMNS
from service.crs import ModelCrs
from service.features import FeatureCodeConfig
from service.store import StoredFeature, StoredPoint, encode_sensitivity

#: Modes whose consecutive points form polylines.
LINE_MODES: frozenset[str] = frozenset(("contour", "profile"))
#: Leading characters a spreadsheet may take as a formula (OWASP CSV injection).
FORMULA_LEADS: tuple[str, ...] = ("=", "+", "-", "@", "\t", "\r")
#: Minimum vertices for a feature's geometry (fewer: the geometry is null / left out).
MIN_VERTICES: dict[str, int] = {"point": 1, "line": 2, "polygon": 3}


@dataclass(frozen=True, slots=True)
class Run:
    """Consecutive points of one contour/profile run; `id` is its first point's id."""

    mode: str
    label: str
    orientation_id: int | None
    points: tuple[StoredPoint, ...]

    @property
    def id(self) -> int:
        """The run's id: its first point's id."""
        return self.points[0].id

    @property
    def height_m(self) -> float | None:
        """A contour's height (its first point's Z; contours are flat), else None."""
        return self.points[0].z_m if self.mode == "contour" else None


@dataclass(frozen=True, slots=True)
class MapData:
    """What an export writes: points, digitised features, the CRS and the feature codes."""

    points: Sequence[StoredPoint]
    crs: ModelCrs
    features: Sequence[StoredFeature] = ()
    codes: Mapping[str, FeatureCodeConfig] = field(default_factory=dict)


def runs(points: Iterable[StoredPoint]) -> list[Run]:
    """Group consecutive contour/profile points with equal (mode, label, orientation id);
    runs of fewer than two points are left out (they are points, not lines)."""
    out: list[Run] = []
    cur: list[StoredPoint] = []
    key: tuple[str, str, int | None] | None = None

    def flush() -> None:
        if key is not None and len(cur) >= 2:
            out.append(Run(key[0], key[1], key[2], tuple(cur)))

    for p in points:
        k = (p.mode, p.label, p.orientation_id)
        if p.mode in LINE_MODES and k == key:
            cur.append(p)
            continue
        flush()
        cur = [p]
        key = k if p.mode in LINE_MODES else None
    flush()
    return out


def feature_coords(f: StoredFeature) -> list[tuple[float, float, float]] | None:
    """The feature's vertices (m) or None when it has too few for its geometry; a polygon's
    ring is returned closed (first vertex repeated at the end)."""
    pts = [(v.x_m, v.y_m, v.z_m) for v in f.vertices]
    if len(pts) < MIN_VERTICES.get(f.geometry, 1):
        return None
    if f.geometry == "polygon" and pts[0] != pts[-1]:
        pts.append(pts[0])
    return pts


# --------------------------------------------------------------------------- CSV
def neutralise(value: str) -> str:
    """OWASP CSV injection rule: a text cell that begins with = + - @ tab or CR gets a leading
    apostrophe so a spreadsheet shows it as text (the csv module quotes as needed)."""
    return "'" + value if value.startswith(FORMULA_LEADS) else value


def crs_label(crs: ModelCrs) -> str:
    """A short CRS name for a cell / comment: "EPSG:<n>", "local", or the WKT's name."""
    if crs.epsg is not None:
        return f"EPSG:{crs.epsg}"
    return crs.text if crs.local else crs.name


def to_csv(points: Iterable[StoredPoint], crs: ModelCrs) -> str:
    """CSV: a header row of the store's columns (POINT_COLUMNS) and `crs`, one row per point."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*POINT_COLUMNS, "crs"])
    name = neutralise(crs_label(crs))
    for p in points:
        d = p.to_dict()  # floats are written with repr precision (round-trip exact)
        row: list[Any] = []
        for c in POINT_COLUMNS:
            v = d[c]
            if isinstance(v, dict):  # the sensitivity: its JSON object, as the store keeps it
                v = json.dumps(v, separators=(",", ":"))
            row.append("" if v is None else neutralise(v) if isinstance(v, str) else v)
        row.append(name)
        w.writerow(row)
    return buf.getvalue()


# --------------------------------------------------------------------------- GeoJSON
def _feature_props(f: StoredFeature) -> dict[str, Any]:
    return {"kind": "feature", "code": f.code, "geometry_type": f.geometry, "label": f.label,
            "orientation_id": f.orientation_id, "t_start_s": f.t_start_s,
            "t_end_s": f.t_end_s, "state": f.state, "vertex_ids": [v.id for v in f.vertices]}


def geojson_geometry(kind: str, coords: list[tuple[float, float, float]] | None
                     ) -> dict[str, Any] | None:
    """A GeoJSON geometry of `kind` (point / line / polygon) from 3-D positions."""
    if coords is None:
        return None
    if kind == "point":
        return {"type": "Point", "coordinates": list(coords[0])}
    if kind == "polygon":
        return {"type": "Polygon", "coordinates": [[list(c) for c in coords]]}
    return {"type": "LineString", "coordinates": [list(c) for c in coords]}


class CoordMapper:
    """Model (x, y, z) -> output positions: identity (model CRS) or WGS 84 lon/lat, in bulk."""

    def __init__(self, crs: ModelCrs, lonlat: bool) -> None:
        self.crs = crs
        self.lonlat = lonlat

    def many(self, pts: Sequence[tuple[float, float, float]]
             ) -> list[tuple[float, float, float]]:
        """Transform a list of model positions (heights unchanged)."""
        if not self.lonlat or not pts:
            return [tuple(p) for p in pts]  # type: ignore[misc]
        lon, lat = self.crs.to_lonlat([p[0] for p in pts], [p[1] for p in pts])
        return [(a, b, p[2]) for a, b, p in zip(lon, lat, pts, strict=True)]


def crs_members(crs: ModelCrs, lonlat: bool) -> dict[str, Any]:
    """The members naming the CRS of a GeoJSON document: RFC 7946 lon/lat has none but our
    foreign member `dsplotter:crs`; model coordinates also get the 2008-style `crs` member so
    GDAL / QGIS read them in the right CRS (prior arrangement, RFC 7946 §4)."""
    info = {**crs.describe(), "coordinates": "OGC:CRS84 longitude, latitude (deg), height "
            "as measured (m)" if lonlat else "model x east, y north, z up (m) in this CRS"}
    if lonlat:
        return {"dsplotter:crs": info}
    info["note"] = ("not RFC 7946 WGS 84: model coordinates by prior arrangement (RFC 7946 "
                    "§4)" + ("; the model has no geographic reference" if crs.local else ""))
    name = crs.uri if (crs.uri and not crs.local) else crs.wkt
    if crs.epsg is not None:
        name = f"urn:ogc:def:crs:EPSG::{crs.epsg}"
    return {"crs": {"type": "name", "properties": {"name": name}}, "dsplotter:crs": info}


def to_geojson(data: MapData, *, model: bool = False) -> dict[str, Any]:
    """A FeatureCollection: a Point per point (properties = the other columns), a LineString
    per contour/profile run and the digitised features (Point / LineString / Polygon).

    Georeferenced CRS: RFC 7946 WGS 84 longitude / latitude (heights unchanged), unless
    `model` (then model coordinates with a `crs` member). "local": always model coordinates,
    and the document says there is no geographic reference."""
    lonlat = not model and not data.crs.local
    cm = CoordMapper(data.crs, lonlat)
    pts = list(data.points)
    feats: list[dict[str, Any]] = []
    xyz = cm.many([(p.x_m, p.y_m, p.z_m) for p in pts])
    for p, c in zip(pts, xyz, strict=True):
        props = {k: v for k, v in p.to_dict().items() if k not in ("x_m", "y_m", "z_m")}
        if lonlat:
            props.update(x_m=p.x_m, y_m=p.y_m, z_m=p.z_m)
        feats.append({"type": "Feature", "id": p.id,
                      "geometry": {"type": "Point", "coordinates": list(c)},
                      "properties": {"kind": "point", **props}})
    for r in runs(pts):
        line = cm.many([(q.x_m, q.y_m, q.z_m) for q in r.points])
        feats.append({"type": "Feature", "id": f"run-{r.id}",
                      "geometry": {"type": "LineString", "coordinates": [list(c) for c in line]},
                      "properties": {"kind": r.mode, "mode": r.mode, "label": r.label,
                                     "height_m": r.height_m,
                                     "orientation_id": r.orientation_id,
                                     "point_ids": [q.id for q in r.points]}})
    for f in data.features:
        coords = feature_coords(f)
        geom = geojson_geometry(f.geometry, cm.many(coords) if coords else None)
        feats.append({"type": "Feature", "id": f"feature-{f.id}", "geometry": geom,
                      "properties": _feature_props(f)})
    return {"type": "FeatureCollection", **crs_members(data.crs, lonlat), "features": feats}


# --------------------------------------------------------------------------- DXF
def _layer(name: str) -> str:
    """A DXF-safe layer name."""
    bad = '<>/\\":;?*|=`'
    s = "".join("_" if c in bad or ord(c) < 32 else c for c in name).strip()
    return s[:200] or "0"


def height_name(z_m: float) -> str:
    """A contour height for a layer name: up to mm, trailing zeros dropped (120.5, 95)."""
    s = f"{z_m:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def point_layer(p: StoredPoint, codes: Mapping[str, FeatureCodeConfig]) -> str:
    """DXF layer of a recorded point: its code's layer, POINTS_<code>, or POINTS_<mode>."""
    if p.code:
        spec = codes.get(p.code)
        return _layer(spec.layer if spec else f"POINTS_{p.code}")
    return _layer(f"POINTS_{p.mode}")


def run_layer(r: Run) -> str:
    """DXF layer of a run: CONTOUR_<height> or PROFILE_<label> (PROFILE without a label)."""
    if r.mode == "contour":
        return _layer(f"CONTOUR_{height_name(r.points[0].z_m)}")
    return _layer(f"{r.mode.upper()}_{r.label}" if r.label else r.mode.upper())


def feature_layer(f: StoredFeature, codes: Mapping[str, FeatureCodeConfig]) -> str:
    """DXF layer of a digitised feature: its code's configured layer, else the code."""
    spec = codes.get(f.code)
    return _layer(spec.layer if spec else f.code)


def dxf_comments(crs: ModelCrs) -> list[str]:
    """The 999 comment lines at the head of the DXF."""
    return [f"dsplotter export; CRS {crs_label(crs)} ({crs.name}); units metre; "
            "x east, y north, z up",
            f"CRS URI {crs.uri or 'none'}"]


def to_dxf(data: MapData, text_height_m: float = 0.5) -> str:
    """DXF R2010 text (see the module docstring). Labels are TEXT `text_height_m` high, placed
    half a text height east of the point."""
    import ezdxf  # imported on use: it is only needed for this export
    from ezdxf.lldxf.const import DXFValueError

    doc = ezdxf.new("R2010")
    doc.header["$INSUNITS"] = 6  # metres
    doc.appids.add("DSPLOTTER")
    msp = doc.modelspace()
    layers = doc.layers
    lo = [float("inf")] * 3
    hi = [float("-inf")] * 3

    def grow(*pts: tuple[float, float, float]) -> None:
        for p in pts:
            for i in range(3):
                lo[i] = min(lo[i], p[i])
                hi[i] = max(hi[i], p[i])

    def layer(name: str, rgb: tuple[int, int, int] | None = None) -> str:
        if name not in layers:
            lay = layers.add(name)
            if rgb is not None:
                lay.rgb = rgb
        return name

    for p in data.points:
        spec = data.codes.get(p.code) if p.code else None
        lname = layer(point_layer(p, data.codes), spec.rgb if spec else None)
        e = msp.add_point((p.x_m, p.y_m, p.z_m), dxfattribs={"layer": lname})
        xd = [(1000, f"id={p.id}"), (1000, f"label={p.label}"), (1000, f"code={p.code}"),
              (1000, f"mode={p.mode}")]
        if p.ground_m_per_um is not None:  # the precision (the full sensitivity is in GPKG)
            xd.append((1000, f"ground_m_per_um={p.ground_m_per_um!r}"))
        e.set_xdata("DSPLOTTER", xd)
        grow((p.x_m, p.y_m, p.z_m))
        if p.label:
            at = (p.x_m + text_height_m * 0.5, p.y_m, p.z_m)
            try:
                t = msp.add_text(p.label, height=text_height_m,
                                 dxfattribs={"layer": lname, "insert": at})
            except DXFValueError:  # a label ezdxf cannot store: leave the text out
                continue
            t.set_xdata("DSPLOTTER", [(1000, f"point_id={p.id}"), (1000, f"code={p.code}")])
            width = text_height_m * 0.9 * len(p.label)
            grow(at, (at[0] + width, at[1] + text_height_m, at[2]))
    for r in runs(data.points):
        verts = [(q.x_m, q.y_m, q.z_m) for q in r.points]
        msp.add_polyline3d(verts, dxfattribs={"layer": layer(run_layer(r))})
        grow(*verts)
    for f in data.features:
        coords = feature_coords(f)
        if coords is None:
            continue
        spec = data.codes.get(f.code)
        lname = layer(feature_layer(f, data.codes), spec.rgb if spec else None)
        if f.geometry == "point":
            e = msp.add_point(coords[0], dxfattribs={"layer": lname})
        else:
            ring = coords[:-1] if f.geometry == "polygon" else coords
            e = msp.add_polyline3d(ring, close=f.geometry == "polygon",
                                   dxfattribs={"layer": lname})
        e.set_xdata("DSPLOTTER", [(1000, f"feature_id={f.id}"), (1000, f"code={f.code}"),
                                  (1000, f"label={f.label}")])
        grow(*coords)
    if lo[0] > hi[0]:  # nothing drawn: an empty extent at the origin
        lo, hi = [0.0] * 3, [0.0] * 3
    # ezdxf writes $EXTMIN / $EXTMAX from the modelspace layout's extents when saving
    msp.reset_extents(tuple(lo), tuple(hi))
    doc.header["$EXTMIN"] = tuple(lo)
    doc.header["$EXTMAX"] = tuple(hi)
    buf = io.StringIO()
    doc.write(buf)
    head = "".join(f"999\n{c}\n" for c in dxf_comments(data.crs))
    return head + buf.getvalue()


# --------------------------------------------------------------------------- GeoPackage
def _wkb(kind: str, coords: list[tuple[float, float, float]] | None) -> bytes | None:
    """ISO WKB (little endian, Z) of a point / line / polygon; None for no geometry."""
    if coords is None:
        return None
    if kind == "point":
        return struct.pack("<BIddd", 1, 1001, *coords[0])
    flat = [c for p in coords for c in p]
    if kind == "polygon":
        return struct.pack(f"<BIII{len(flat)}d", 1, 1003, 1, len(coords), *flat)
    return struct.pack(f"<BII{len(flat)}d", 1, 1002, len(coords), *flat)


#: GeoPackage column kinds: int (nullable), float (nullable), str, time (Unix s -> UTC DateTime).
Column = tuple[str, list[Any]]


def _gpkg_layer(path: Path, name: str, geometry_type: str, geoms: list[bytes | None],
                columns: dict[str, Column], crs: ModelCrs, append: bool) -> None:
    import warnings

    import numpy as np
    import pyogrio.raw

    fields = list(columns)
    arrays: list[Any] = []
    masks: list[Any] = []
    tz: dict[str, Any] = {}
    for k in fields:
        kind, vals = columns[k]
        mask = np.array([v is None for v in vals], dtype=bool)
        if kind == "int":
            arrays.append(np.array([0 if v is None else int(v) for v in vals], dtype=np.int64))
        elif kind == "float":
            arrays.append(np.array([0.0 if v is None else float(v) for v in vals],
                                   dtype=np.float64))
        elif kind == "time":
            arrays.append(np.array([np.datetime64(round(v * 1000), "ms") for v in vals],
                                   dtype="datetime64[ms]"))
            tz[k] = np.full(len(vals), 100, dtype=np.int32)  # GDAL TZFlag 100: UTC
        else:
            arrays.append(np.array(["" if v is None else str(v) for v in vals], dtype=object))
        masks.append(mask if mask.any() else None)
    geom = np.array(geoms, dtype=object)
    opts: dict[str, str] = {"SRID": "-1"} if crs.local else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "crs not provided" for local: intended (srs_id -1)
        pyogrio.raw.write(str(path), geom, arrays, fields=fields, field_mask=masks, layer=name,
                          driver="GPKG", geometry_type=geometry_type,
                          crs=None if crs.local else crs.wkt, append=append,
                          layer_options=opts, gdal_tz_offsets=tz or None,
                          dataset_options=None if append else {"VERSION": "1.3"})


def to_gpkg(data: MapData) -> bytes:
    """A GeoPackage (bytes) with the layers points, contours, profiles and features, written
    by GDAL (pyogrio) in the model CRS."""
    pts = list(data.points)
    all_runs = runs(pts)
    with tempfile.TemporaryDirectory(prefix="dsplotter-gpkg-") as tmp:
        path = Path(tmp) / "export.gpkg"
        cols: dict[str, Column] = {
            "point_id": ("int", [p.id for p in pts]), "time": ("time", [p.t_s for p in pts]),
            "t_s": ("float", [p.t_s for p in pts]), "mode": ("str", [p.mode for p in pts]),
            "label": ("str", [p.label for p in pts]), "code": ("str", [p.code for p in pts]),
            "trigger": ("str", [p.trigger for p in pts]),
            "orientation_id": ("int", [p.orientation_id for p in pts]),
            **{k: ("float", [getattr(p, k) for p in pts])
               for k in COORD_COLUMNS},
            "seq": ("int", [p.seq for p in pts]),
            # the precision of each point (issue 16): null where unknown (stored before it)
            "ground_m_per_um": ("float", [p.ground_m_per_um for p in pts]),
            "sensitivity": ("str", [encode_sensitivity(p.sensitivity) for p in pts])}
        _gpkg_layer(path, "points", "Point Z",
                    [_wkb("point", [(p.x_m, p.y_m, p.z_m)]) for p in pts], cols, data.crs,
                    append=False)
        for mode, lname in (("contour", "contours"), ("profile", "profiles")):
            rs = [r for r in all_runs if r.mode == mode]
            rcols: dict[str, Column] = {
                "run_id": ("int", [r.id for r in rs]), "label": ("str", [r.label for r in rs])}
            if mode == "contour":
                rcols["height_m"] = ("float", [r.points[0].z_m for r in rs])
            rcols.update({
                "orientation_id": ("int", [r.orientation_id for r in rs]),
                "time": ("time", [r.points[0].t_s for r in rs]),
                "t_start_s": ("float", [r.points[0].t_s for r in rs]),
                "t_end_s": ("float", [r.points[-1].t_s for r in rs]),
                "point_count": ("int", [len(r.points) for r in rs]),
                "first_point_id": ("int", [r.points[0].id for r in rs]),
                "last_point_id": ("int", [r.points[-1].id for r in rs])})
            _gpkg_layer(path, lname, "LineString Z",
                        [_wkb("line", [(q.x_m, q.y_m, q.z_m) for q in r.points]) for r in rs],
                        rcols, data.crs, append=True)
        fs = list(data.features)
        fcols: dict[str, Column] = {
            "feature_id": ("int", [f.id for f in fs]), "code": ("str", [f.code for f in fs]),
            "geometry_type": ("str", [f.geometry for f in fs]),
            "label": ("str", [f.label for f in fs]),
            "dxf_layer": ("str", [feature_layer(f, data.codes) for f in fs]),
            "state": ("str", [f.state for f in fs]),
            "orientation_id": ("int", [f.orientation_id for f in fs]),
            "time": ("time", [f.t_start_s for f in fs]),
            "t_start_s": ("float", [f.t_start_s for f in fs]),
            "t_end_s": ("float", [f.t_end_s for f in fs]),
            "vertex_count": ("int", [len(f.vertices) for f in fs])}
        _gpkg_layer(path, "features", "Unknown",
                    [_wkb(f.geometry, feature_coords(f)) for f in fs], fcols, data.crs,
                    append=True)
        return path.read_bytes()


def _gpkg_job(points: Sequence[StoredPoint], crs_text: str, features: Sequence[StoredFeature],
              codes: Mapping[str, FeatureCodeConfig]) -> bytes:
    from service.crs import parse_crs

    return to_gpkg(MapData(points, parse_crs(crs_text), features, codes))


def to_gpkg_isolated(data: MapData, timeout_s: float = 300.0) -> bytes:
    """`to_gpkg` in a spawned child process (ended when it is done). GDAL holds the GIL while
    it writes (measured up to ~0.2 s per layer): where the API shares a process with the control
    loop (`api.process = "inline"`, tests) the export must not run on one of its threads."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        fut = pool.submit(_gpkg_job, list(data.points), data.crs.text, list(data.features),
                          dict(data.codes))
        return fut.result(timeout=timeout_s)
