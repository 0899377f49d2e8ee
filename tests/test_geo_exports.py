"""The model CRS (service/crs.py) and the exports (api/export.py) on synthetic stored data, read
back by foreign clients: GDAL (`ogrinfo` of Debian's gdal-bin, and pyogrio's own GDAL), ezdxf,
Python's csv, and pyproj run independently of service/crs.py."""

from __future__ import annotations

import csv
import io
import json
import shutil
import sqlite3
import subprocess
from pathlib import Path
from typing import Any

import ezdxf
import pyogrio
import pyogrio.raw
import pytest
from pyproj import CRS, Transformer

from api import export
from service.config import ConfigFileError, load_config
from service.crs import LOCAL_WKT, CrsInvalid, parse_crs
from service.features import FeaturesConfig
from service.store import StoredFeature, StoredPoint, StoredVertex

OGRINFO = shutil.which("ogrinfo")
needs_ogrinfo = pytest.mark.skipif(OGRINFO is None, reason="Debian gdal-bin (ogrinfo) missing: "
                                   "make sysdeps")
E0, N0 = 500123.456, 5000789.012  # a model point in UTM zone 33N (m)


SENS = (("xl_mm", 0.0098, -0.0001, 0.0003), ("yl_mm", 0.0001, 0.0099, -0.0021))


def _pt(i: int, mode: str, x: float, y: float, z: float, label: str = "", code: str = "",
        oid: int | None = 1) -> StoredPoint:
    """Point 1 carries a precision (ground_m_per_um, sensitivity); the others none (stored
    before issue 16)."""
    return StoredPoint(i, 1.8e9 + i, mode, x, y, z, 10.0 + i, 20.0, 30.0, 40.0 - i, oid, label,
                       code, "rest", 100 + i, *((0.0123, SENS) if i == 1 else (None, None)))


def _v(i: int, x: float, y: float, z: float) -> StoredVertex:
    return StoredVertex(i, 1.8e9 + 50 + i, x, y, z, 1.0, 2.0, 3.0, 4.0, "foot", 0)


def sample(crs_text: str) -> export.MapData:
    """Spot heights (one with a formula label), a contour run at 120.25 m, a profile run, a
    polygon (BLD) and an open line (RD)."""
    pts = [
        _pt(1, "point", E0, N0, 101.5, "=HYPERLINK(\"http://x\",\"y\")", "SH"),
        _pt(2, "contour", E0 + 10.0, N0 + 1.0, 120.25, "c120"),
        _pt(3, "contour", E0 + 20.0, N0 + 3.0, 120.25, "c120"),
        _pt(4, "contour", E0 + 30.0, N0 + 2.0, 120.25, "c120"),
        _pt(5, "profile", E0 - 5.0, N0 - 5.0, 99.0, "p1"),
        _pt(6, "profile", E0 - 15.0, N0 - 5.0, 98.0, "p1"),
        _pt(7, "point", E0 + 40.0, N0 + 40.0, 104.0, "+cmd|' /C calc'!A0", ""),
    ]
    feats = [
        StoredFeature(1, "BLD", "polygon", "house 12", 1, 1.8e9 + 50, 1.8e9 + 60, "closed",
                      (_v(1, E0 + 100.0, N0 + 100.0, 110.0), _v(2, E0 + 112.5, N0 + 100.0, 110.2),
                       _v(3, E0 + 112.5, N0 + 108.0, 110.4), _v(4, E0 + 100.0, N0 + 108.0, 110.1))),
        StoredFeature(2, "RD", "line", "", 1, 1.8e9 + 70, None, "open",
                      (_v(5, E0 - 50.0, N0, 100.0), _v(6, E0 - 20.0, N0 + 12.0, 100.5))),
    ]
    return export.MapData(pts, parse_crs(crs_text), feats, FeaturesConfig().by_code())


def _ogrinfo(*args: str) -> str:
    assert OGRINFO is not None
    r = subprocess.run([OGRINFO, "-ro", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


# ------------------------------------------------------------------------------- CRS
def test_utm33n_point_to_lonlat_and_back_within_a_millimetre() -> None:
    crs = parse_crs("EPSG:32633")
    lon, lat = crs.to_lonlat([E0], [N0])
    # pyproj run independently: EPSG:32633 -> EPSG:4326 (lat, lon axis order) and back
    fwd = Transformer.from_crs(CRS.from_epsg(32633), CRS.from_epsg(4326))
    lat_ref, lon_ref = fwd.transform(E0, N0)
    assert 14.9 < lon[0] < 15.1 and 45.0 < lat[0] < 45.3  # near the central meridian, 45° N
    assert abs(lon[0] - lon_ref) < 1e-9 and abs(lat[0] - lat_ref) < 1e-9  # ~0.1 mm
    back = Transformer.from_crs(CRS.from_epsg(4326), CRS.from_epsg(32633))
    e, n = back.transform(lat[0], lon[0])
    assert abs(e - E0) < 1e-3 and abs(n - N0) < 1e-3
    x, y = crs.from_lonlat(lon, lat)
    assert abs(x[0] - E0) < 1e-3 and abs(y[0] - N0) < 1e-3


@pytest.mark.parametrize(("value", "text"), [
    ("EPSG:32633", "EPSG:32633"), ("epsg:25832", "EPSG:25832"),
    ("http://www.opengis.net/def/crs/EPSG/0/32633", "EPSG:32633"), ("LOCAL", "local")])
def test_crs_values_are_normalised(value: str, text: str) -> None:
    assert parse_crs(value).text == text


@pytest.mark.parametrize(("value", "named"), [
    ("EPSG:999999", "EPSG:999999"), ("EPSG:4326", "geographic"), ("32633", "EPSG:32633"),
    ("PROJCS[nonsense", "PROJCS[nonsense"), ("", "crs")])
def test_bad_crs_is_refused_naming_it(value: str, named: str) -> None:
    with pytest.raises(CrsInvalid, match=named.replace("[", r"\[")):
        parse_crs(value)


def test_wkt_crs_keeps_its_epsg_identity() -> None:
    c = parse_crs(CRS.from_epsg(25833).to_wkt())
    assert c.epsg == 25833 and c.uri == "http://www.opengis.net/def/crs/EPSG/0/25833"


def test_config_default_crs_is_validated_at_load(tmp_path: Path) -> None:
    from service.demo import DATA

    base = (DATA / "default.toml").read_text()
    assert "[orientation]" not in base  # the default: "local"
    p = tmp_path / "c.toml"
    p.write_text(base)
    assert load_config(p).orientation.crs == "local"
    p.write_text(base + '\n[orientation]\ncrs = "epsg:32633"\n')
    assert load_config(p).orientation.crs == "EPSG:32633"
    p.write_text(base + '\n[orientation]\ncrs = "EPSG:12345"\n')
    with pytest.raises(ConfigFileError, match=r"orientation\.crs.*EPSG:12345"):
        load_config(p)


# ------------------------------------------------------------------------------- CSV
def test_csv_neutralises_formulas_and_names_the_crs() -> None:
    d = sample("EPSG:32633")
    rows = list(csv.DictReader(io.StringIO(export.to_csv(d.points, d.crs))))
    assert rows[0]["label"] == "'=HYPERLINK(\"http://x\",\"y\")"
    assert rows[6]["label"] == "'+cmd|' /C calc'!A0"
    assert rows[1]["label"] == "c120"  # ordinary text untouched
    assert all(r["crs"] == "EPSG:32633" for r in rows)
    assert float(rows[0]["x_m"]) == E0  # numbers stay numbers (also negative ones)
    for lead in ("=", "+", "-", "@", "\t", "\r"):
        assert export.neutralise(lead + "1+1") == "'" + lead + "1+1"
    assert export.neutralise("a=b") == "a=b"
    local = export.to_csv([_pt(1, "point", -4.5, 2.0, 1.0, "-x")], parse_crs("local"))
    row = next(csv.DictReader(io.StringIO(local)))
    assert row["x_m"] == "-4.5" and row["label"] == "'-x" and row["crs"] == "local"


# ------------------------------------------------------------------------------- GeoPackage
def _gpkg(tmp_path: Path, crs_text: str) -> Path:
    path = tmp_path / f"out-{crs_text.replace(':', '')}.gpkg"
    path.write_bytes(export.to_gpkg(sample(crs_text)))
    return path


def test_geopackage_read_by_gdal_utm(tmp_path: Path) -> None:
    d = sample("EPSG:32633")
    path = _gpkg(tmp_path, "EPSG:32633")
    layers = {name: gt for name, gt in pyogrio.list_layers(path)}
    assert layers == {"points": "Point Z", "contours": "LineString Z",
                      "profiles": "LineString Z", "features": "Unknown"}
    meta, _fids, geoms, fields = pyogrio.raw.read(path, layer="points")
    assert meta["crs"] == "EPSG:32633"
    assert len(geoms) == len(d.points)
    cols = {n: fields[i] for i, n in enumerate(meta["fields"])}
    assert list(cols["label"]) == [p.label for p in d.points]  # verbatim in a GIS format
    assert list(cols["code"]) == [p.code for p in d.points]
    assert list(cols["orientation_id"]) == [1] * len(d.points)
    for k in ("xl_mm", "yl_mm", "xr_mm", "yr_mm", "t_s"):
        assert list(cols[k]) == [getattr(p, k) for p in d.points]
    # the precision: point 1's, null (not 0, not "") for the points without one
    assert cols["ground_m_per_um"][0] == 0.0123
    assert json.loads(cols["sensitivity"][0]) == {"xl_mm": [0.0098, -0.0001, 0.0003],
                                                  "yl_mm": [0.0001, 0.0099, -0.0021]}
    with sqlite3.connect(path) as c:
        nulls = c.execute("SELECT COUNT(*) FROM points WHERE ground_m_per_um IS NULL AND "
                          "sensitivity IS NULL").fetchone()[0]
    assert nulls == len(d.points) - 1
    meta, _f, geoms, fields = pyogrio.raw.read(path, layer="contours", return_fids=True)
    cols = {n: fields[i] for i, n in enumerate(meta["fields"])}
    assert list(cols["height_m"]) == [120.25] and list(cols["label"]) == ["c120"]
    # the CRS row in gpkg_spatial_ref_sys, and every layer points at it
    with sqlite3.connect(path) as c:
        srs = c.execute("SELECT organization, organization_coordsys_id FROM "
                        "gpkg_spatial_ref_sys WHERE srs_id = 32633").fetchone()
        used = {r[0] for r in c.execute("SELECT srs_id FROM gpkg_geometry_columns")}
    assert srs == ("EPSG", 32633) and used == {32633}


@needs_ogrinfo
def test_geopackage_read_by_ogrinfo_coordinates_codes_and_types(tmp_path: Path) -> None:
    path = _gpkg(tmp_path, "EPSG:32633")
    out = _ogrinfo("-al", str(path))
    assert 'ID["EPSG",32633]' in out
    assert f"POINT Z ({E0} {N0} 101.5)" in out
    assert "LINESTRING Z (500133.456 5000790.012 120.25," in out
    assert "POLYGON Z ((500223.456 5000889.012 110," in out
    assert "code (String) = BLD" in out and "code (String) = RD" in out
    assert "dxf_layer (String) = BUILDINGS" in out
    assert "height_m (Real) = 120.25" in out


def test_local_geopackage_uses_the_undefined_cartesian_srs(tmp_path: Path) -> None:
    path = _gpkg(tmp_path, "local")
    with sqlite3.connect(path) as c:
        used = {r[0] for r in c.execute("SELECT srs_id FROM gpkg_geometry_columns")}
        name = c.execute("SELECT srs_name FROM gpkg_spatial_ref_sys WHERE srs_id = -1"
                         ).fetchone()[0]
    assert used == {-1} and name == "Undefined Cartesian SRS"
    info = pyogrio.read_info(path, layer="points")
    assert "Undefined Cartesian SRS" in info["crs"]


# ------------------------------------------------------------------------------- GeoJSON
def test_geojson_is_rfc7946_lonlat_and_gdal_reads_it_back_to_the_millimetre(
        tmp_path: Path) -> None:
    d = sample("EPSG:32633")
    gj = export.to_geojson(d)
    assert "crs" not in gj  # RFC 7946: no crs member, WGS 84 implied
    assert gj["dsplotter:crs"]["crs"] == "EPSG:32633"
    path = tmp_path / "o.geojson"
    path.write_text(json.dumps(gj))
    meta, _f, _geoms, fields = pyogrio.raw.read(path)
    assert meta["crs"] == "EPSG:4326"
    kinds = {n: fields[i] for i, n in enumerate(meta["fields"])}["kind"]
    assert list(kinds).count("point") == len(d.points)
    back = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True)
    for f in gj["features"]:
        if f["properties"]["kind"] != "point":
            continue
        lon, lat, z = f["geometry"]["coordinates"]
        e, n = back.transform(lon, lat)
        p = next(q for q in d.points if q.id == f["id"])
        assert abs(e - p.x_m) < 1e-3 and abs(n - p.y_m) < 1e-3 and z == p.z_m
    poly = next(f for f in gj["features"] if f["geometry"]
                and f["geometry"]["type"] == "Polygon")
    ring = poly["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) == 5 and poly["properties"]["code"] == "BLD"


def test_geojson_model_coordinates_carry_the_crs_for_gdal(tmp_path: Path) -> None:
    d = sample("EPSG:32633")
    path = tmp_path / "m.geojson"
    path.write_text(json.dumps(export.to_geojson(d, model=True)))
    meta, _f, _geoms, _fields = pyogrio.raw.read(path)
    assert meta["crs"] == "EPSG:32633"
    assert pyogrio.read_info(path)["total_bounds"][0] == pytest.approx(E0 - 50.0)


def test_local_geojson_says_there_is_no_geographic_reference(tmp_path: Path) -> None:
    gj = export.to_geojson(sample("local"))
    assert gj["dsplotter:crs"]["georeferenced"] is False
    assert "no geographic reference" in gj["dsplotter:crs"]["note"]
    assert gj["crs"]["properties"]["name"] == LOCAL_WKT
    path = tmp_path / "l.geojson"
    path.write_text(json.dumps(gj))
    info = pyogrio.read_info(path)
    assert "dsplotter local model" in info["crs"]  # not EPSG:4326: metres are not degrees
    assert info["total_bounds"][0] == pytest.approx(E0 - 50.0)


@needs_ogrinfo
def test_gdal_refuses_to_reproject_a_local_model(tmp_path: Path) -> None:
    path = tmp_path / "l.geojson"
    path.write_text(json.dumps(export.to_geojson(sample("local"))))
    r = subprocess.run(["ogr2ogr", "-t_srs", "EPSG:3857", "-f", "GeoJSON",
                        str(tmp_path / "x.geojson"), str(path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "transform" in r.stderr.lower()
    assert "Invalid latitude" not in r.stderr


# ------------------------------------------------------------------------------- DXF
def _dxf(d: export.MapData) -> Any:
    return ezdxf.read(io.StringIO(export.to_dxf(d)))


def test_dxf_layers_labels_codes_and_extents() -> None:
    d = sample("EPSG:32633")
    text = export.to_dxf(d)
    assert text.startswith("999\ndsplotter export; CRS EPSG:32633 (WGS 84 / UTM zone 33N)")
    doc = ezdxf.read(io.StringIO(text))
    msp = doc.modelspace()
    layers = {e.dxf.layer for e in msp}
    assert {"SPOT_HEIGHTS", "CONTOUR_120.25", "PROFILE_p1", "BUILDINGS", "ROADS",
            "POINTS_point"} <= layers
    pts = {tuple(e.dxf.location): e for e in msp.query("POINT")}
    sh = pts[(E0, N0, 101.5)]
    assert sh.dxf.layer == "SPOT_HEIGHTS"
    xd = [(str(c), v) for c, v in sh.get_xdata("DSPLOTTER")]
    assert ("1000", "code=SH") in xd and ("1000", "ground_m_per_um=0.0123") in xd
    other = pts[(E0 + 40.0, N0 + 40.0, 104.0)]  # no precision stored: no such entry
    assert not any(v.startswith("ground_m_per_um") for _c, v in other.get_xdata("DSPLOTTER"))
    texts = {t.dxf.text: t for t in msp.query("TEXT")}
    assert set(texts) == {p.label for p in d.points if p.label}
    assert texts["c120"].dxf.layer == "CONTOUR_120.25" or texts["c120"].dxf.layer.startswith(
        "POINTS_")
    poly = next(e for e in msp.query("POLYLINE") if e.dxf.layer == "BUILDINGS")
    assert poly.is_closed and len(list(poly.points())) == 4
    lo, hi = doc.header["$EXTMIN"], doc.header["$EXTMAX"]
    allx = [p.x_m for p in d.points] + [v.x_m for f in d.features for v in f.vertices]
    ally = [p.y_m for p in d.points] + [v.y_m for f in d.features for v in f.vertices]
    assert lo[0] == pytest.approx(min(allx)) and lo[1] == pytest.approx(min(ally))
    assert hi[1] == pytest.approx(max(ally))
    assert max(allx) <= hi[0] <= max(allx) + 50.0  # + the width of the last labels
    assert abs(lo[0]) < 1e19 and abs(hi[0]) < 1e19 and lo[2] == pytest.approx(98.0)
    assert doc.header["$INSUNITS"] == 6


def test_empty_dxf_has_a_finite_extent() -> None:
    doc = _dxf(export.MapData([], parse_crs("local")))
    assert tuple(doc.header["$EXTMIN"]) == (0.0, 0.0, 0.0)
    assert tuple(doc.header["$EXTMAX"]) == (0.0, 0.0, 0.0)


@needs_ogrinfo
def test_dxf_read_by_gdal_labels_layers_and_points(tmp_path: Path) -> None:
    d = sample("EPSG:32633")
    path = tmp_path / "o.dxf"
    path.write_text(export.to_dxf(d))
    out = _ogrinfo("-al", str(path))
    assert f"POINT Z ({E0} {N0} 101.5)" in out
    assert 'Text (String) = =HYPERLINK("http://x","y")' in out
    assert "Layer (String) = SPOT_HEIGHTS" in out and "Layer (String) = BUILDINGS" in out
    assert "Layer (String) = CONTOUR_120.25" in out
    _meta, _f, geoms, _fields = pyogrio.raw.read(path)
    labelled = sum(1 for p in d.points if p.label)
    assert len(geoms) == len(d.points) + labelled + 2 + 2  # points, texts, runs, features
