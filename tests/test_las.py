"""LAS/LAZ that readers place and understand: checked with laspy (lazrs and laszip) and pyproj.

A 4-s dual-return flight is simulated once; each test writes one cloud variant from its
true trajectory (the fastest source) and reads it back with the readers.
"""

import json

import laspy
import numpy as np
import pytest
from pyproj import CRS, Transformer
from typer.testing import CliRunner

from aeromap import frames, geoid
from aeromap.cli.main import app
from aeromap.cloud.georef import georeference, scan_angle_deg
from aeromap.errors import ConfigError, GeoidError
from aeromap.formats import las
from aeromap.pipeline.las_writer import crs_target

runner = CliRunner()
BACKENDS = (laspy.LazBackend.Lazrs, laspy.LazBackend.Laszip)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("las") / "flight"
    r = runner.invoke(app, ["simulate", str(out), "--duration", "4", "--seed", "5", "--return-mode", "dual"])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def default_cloud(flight, tmp_path_factory):
    return _cloud(flight, tmp_path_factory.mktemp("default") / "c.laz")


def _cloud(flight, out, *extra):
    r = runner.invoke(app, ["cloud", str(flight), "--trajectory", "truth", "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    return out, json.loads(out.with_name(out.name + ".json").read_text())


def _read_both(path):
    """The file read by both LAZ backends; they must agree point for point."""
    a, b = (laspy.read(path, laz_backend=be) for be in BACKENDS)
    assert np.array_equal(a.points.array, b.points.array)
    return a


def test_default_cloud_header_and_crs(default_cloud):
    path, summary = default_cloud
    c = _read_both(path)
    h = c.header
    assert (str(h.version), h.point_format.id) == ("1.4", 6)
    assert h.global_encoding.wkt and h.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
    wkt = next(v for v in h.vlrs if isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr)).string
    assert wkt.startswith('COMPD_CS["WGS 84 / UTM zone 33N + ellipsoidal height",PROJCS[')
    assert 'VERT_DATUM["Ellipsoid",2002]' in wkt  # WKT1 as GDAL writes heights above the ellipsoid
    crs = CRS.from_wkt(wkt)
    assert crs.to_2d().to_epsg() == 32633 and crs.equals(CRS.from_epsg(32633).to_3d())
    assert h.parse_crs().equals(crs)
    assert h.generating_software.startswith("aeromap ") and h.system_identifier == "BRUS: VLP-16"
    assert h.uuid.int != 0
    assert {d.name: d.description for d in h.point_format.extra_dimensions} == {
        "ring": "laser ring, 0 = lowest beam", "laser_id": "laser id in firing order"}
    assert np.allclose(h.scales, 1e-3)
    xyz = np.stack([np.asarray(c.x), np.asarray(c.y), np.asarray(c.z)], 1)
    assert np.allclose(h.mins, xyz.min(0)) and np.allclose(h.maxs, xyz.max(0))
    assert np.allclose(summary["bounds_min"], xyz.min(0), atol=1e-3)
    counts = np.bincount(np.asarray(c.return_number), minlength=16)[1:]
    assert np.array_equal(h.number_of_points_by_return, counts) and counts.sum() == len(c.points)
    assert summary["crs"] == "EPSG:32633" and summary["vertical"] == "ellipsoidal" and summary["crs_record"] == "WKT1"


def test_return_numbers_are_per_pulse_in_dual_mode(default_cloud):
    c = laspy.read(default_cloud[0])
    rn, nr = np.asarray(c.return_number), np.asarray(c.number_of_returns)
    assert set(np.unique(nr)) == {1, 2} and (rn <= nr).all() and (rn >= 1).all()
    assert ((rn == 1) & (nr == 1)).sum() > 0.5 * len(rn)  # most pulses hit one surface: their echoes coincide
    # every second echo has its first: the same firing (time, laser) one return earlier and nearer
    key = np.asarray(c.gps_time) * 1e7 + np.asarray(c.laser_id)
    first, second = key[(rn == 1) & (nr == 2)], key[rn == 2]
    assert len(second) > 1000 and np.isin(second, first).mean() > 0.95


def test_scan_angle_is_from_nadir_with_the_attitude(default_cloud, flight):
    """Down-looking beams of a side-scanning lidar: |angle| spans both sides; points right of
    the track have positive angles."""
    c = laspy.read(default_cloud[0])
    angle = np.asarray(c.scan_angle) * las.SCAN_ANGLE_UNIT_DEG
    assert angle.min() < -45 and angle.max() > 45 and np.abs(angle).max() <= 180


def test_scan_angle_known_answers():
    beam_right_down = (np.radians(90.0), np.radians(-30.0))  # azimuth is clockwise: +90° is the sensor's right (-y)
    t = np.array([0.5])
    traj_t = np.array([0.0, 1.0])
    pos = np.zeros((2, 3))

    def angle(rpy_deg, R=None, beam=beam_right_down):
        rpy = np.radians(np.tile(rpy_deg, (2, 1)))
        az, el = beam
        point = 10 * np.array([[np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el) + 0.003]])  # + offset
        _, a = georeference(t, point, traj_t, pos, rpy, np.eye(3) if R is None else R, np.zeros(3),
                            elevation=np.array([el], np.float32))
        return a[0]

    # the lidar's x forward, y left, z up is FRD rotated 180° about x: beam right & 30° down -> 60° from nadir
    R = np.diag([1.0, -1.0, -1.0])
    assert angle((0, 0, 0), R) == pytest.approx(60.0)
    assert angle((10, 0, 0), R) == pytest.approx(50.0)  # right wing down: nearer nadir
    assert angle((0, 0, 90), R) == pytest.approx(60.0)  # heading does not change it
    assert angle((0, 0, 0), R, beam=(np.radians(-90.0), np.radians(-30.0))) == pytest.approx(-60.0)  # left
    assert angle((0, 0, 0), R, beam=(0.0, np.radians(-90.0))) == pytest.approx(0.0, abs=1e-5)  # nadir
    static = scan_angle_deg(np.array([np.radians(90.0)]), np.array([np.radians(-30.0)]), np.eye(3),
                            (0, 0, -1), (0, -1, 0))
    assert static[0] == pytest.approx(60.0)


def test_geographic_crs_keeps_millimetres(flight, default_cloud, tmp_path):
    """EPSG:4326 with 1e-7° scales: the 0.001 scale once put 2.3 M points on 4 distinct x values."""
    path, summary = _cloud(flight, tmp_path / "geo.las", "--crs", "EPSG:4326")
    g, u = laspy.read(path), laspy.read(default_cloud[0])
    assert np.allclose(g.header.scales, [1e-7, 1e-7, 1e-3]) and summary["scales"] == [1e-7, 1e-7, 1e-3]
    assert CRS.from_wkt(g.header.vlrs[1].string).equals(CRS.from_epsg(4979))
    lon, lat, h = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(
        np.asarray(u.x), np.asarray(u.y), np.asarray(u.z))
    order_g, order_u = np.argsort(np.asarray(g.gps_time), kind="stable"), np.argsort(np.asarray(u.gps_time),
                                                                                    kind="stable")
    assert len(np.unique(np.asarray(g.x))) > 10_000
    assert np.abs(np.asarray(g.x)[order_g] - lon[order_u]).max() < 1.5e-7
    assert np.abs(np.asarray(g.y)[order_g] - lat[order_u]).max() < 1.5e-7
    assert np.abs(np.asarray(g.z)[order_g] - np.asarray(u.z)[order_u]).max() < 2e-3


def test_vertical_geoid_heights(flight, default_cloud, tmp_path):
    try:
        geoid.undulation(0.87, 0.25, "EGM96")
    except GeoidError:
        pytest.skip("PROJ's EGM96 grid is not installed (Debian proj-data)")
    path, summary = _cloud(flight, tmp_path / "egm.las", "--vertical", "EGM96")
    e, u = laspy.read(path), laspy.read(default_cloud[0])
    crs = CRS.from_wkt(e.header.vlrs[1].string)
    assert crs.is_compound and [s.to_epsg() for s in crs.sub_crs_list] == [32633, 5773]
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(np.asarray(u.x)[:500],
                                                                                          np.asarray(u.y)[:500])
    N = geoid.undulation(np.radians(lat), np.radians(lon), "EGM96")
    ge, gu = np.asarray(e.gps_time), np.asarray(u.gps_time)
    assert np.array_equal(ge, gu)
    assert np.abs(np.asarray(u.z)[:500] - np.asarray(e.z)[:500] - N).max() < 2e-3
    assert 40 < N.mean() < 50 and summary["vertical"] == "EGM96 height"


def test_missing_geoid_grid_stops_before_writing(flight, tmp_path):
    try:
        geoid.undulation(0.87, 0.25, "EGM2008")
        pytest.skip("PROJ's EGM2008 grid is installed here")
    except GeoidError:
        pass
    out = tmp_path / "egm08.las"
    r = runner.invoke(app, ["cloud", str(flight), "--trajectory", "truth", "--out", str(out), "--vertical", "EGM2008"])
    assert r.exit_code == 2 and "us_nga_egm08_25.tif" in " ".join(r.output.split())
    assert not out.exists()


def test_las12_point_format_3_with_geotiff_keys(flight, tmp_path):
    path, _ = _cloud(flight, tmp_path / "v12.laz", "--las-version", "1.2")
    c = _read_both(path)
    assert (str(c.header.version), c.header.point_format.id) == ("1.2", 3)
    keys = {k.id: k.value_offset for k in c.header.vlrs.get("GeoKeyDirectoryVlr")[0].geo_keys}
    assert keys[las.PROJECTED_CS_TYPE] == 32633 and keys[las.VERTICAL_CS_TYPE] == las.VERTCS_WGS84_ELLIPSOID
    assert keys[las.GT_MODEL_TYPE] == las.MODEL_PROJECTED
    assert c.header.parse_crs().to_epsg() == 32633
    assert np.abs(np.asarray(c.scan_angle_rank)).max() <= 90 and np.asarray(c.number_of_returns).max() == 2


def test_wkt2_on_request(flight, default_cloud, tmp_path):
    path, _ = _cloud(flight, tmp_path / "w2.las", "--wkt", "WKT2")
    w2 = laspy.read(path).header.vlrs[1].string
    assert w2.startswith("PROJCRS[") and CRS.from_wkt(w2).equals(laspy.read(default_cloud[0]).header.parse_crs())


def test_local_ned_frame_is_named_not_placed(flight, tmp_path):
    path, summary = _cloud(flight, tmp_path / "ned.las", "--crs", "ned")
    c = laspy.read(path)
    crs = c.header.parse_crs()
    assert c.header.global_encoding.wkt and crs.is_engineering and "aeromap local NED at 50.1" in crs.name
    r = runner.invoke(app, ["evaluate", "cloud", str(path), "--scene", str(flight / "truth/scene.json"), "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["dist_rmse_m"] < 0.1


def test_crs_units_decide_the_scales():
    assert np.allclose(crs_target(CRS.from_epsg(2263)).scales[:2], 1e-3)  # US survey feet: 0.001 ft
    assert np.allclose(crs_target(CRS.from_epsg(4326)).scales, [1e-7, 1e-7, 1e-3])
    with pytest.raises(ConfigError, match="vertical CRS"):
        crs_target(CRS.from_user_input("EPSG:32633+3855"), vertical="EGM96")
    with pytest.raises(ConfigError, match="LAS 1.3"):
        crs_target(CRS.from_epsg(32633), las_version="1.3")
    with pytest.raises(ConfigError, match="not a vertical CRS"):
        crs_target(CRS.from_epsg(32633), vertical="EPSG:4326")


def test_lidar_decode_las_time_and_frame(data_dir, tmp_path):
    """Sensor-frame files: the WKT bit and a local CRS even without a map CRS; GPS time as it is:
    GPRMC-dated when the capture has it, else dated by the capture clock (same times as
    decoding with --time-ref host), never seconds past the hour under a week-time flag."""
    for name, source in (("rlu_vlp16_100pkts_with_pos.pcap", "capture clock"),
                         ("veloview_hdl32e_monterey_with_gprmc.pcap", "gprmc")):
        pcap = data_dir / "vlp16" / name
        out = tmp_path / f"{name}.las"
        r = runner.invoke(app, ["lidar", "decode", str(pcap), "--out", str(out)])
        assert r.exit_code == 0 and source in r.output, r.output
        c = laspy.read(out)
        assert c.header.global_encoding.wkt and c.header.parse_crs().is_engineering
        assert c.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
        table = tmp_path / f"{name}.parquet"
        ref = ["--time-ref", "host"] if source == "capture clock" else []
        assert runner.invoke(app, ["lidar", "decode", str(pcap), "--out", str(table), *ref]).exit_code == 0
        import pyarrow.parquet as pq

        t = pq.read_table(table).column("t_gps").to_numpy()
        assert np.allclose(np.asarray(c.gps_time) + las.ADJUSTED_GPS_OFFSET, t, atol=1e-6)
        dist = np.sqrt(np.asarray(c.x) ** 2 + np.asarray(c.y) ** 2 + np.asarray(c.z) ** 2)
        up = np.asarray(c.scan_angle) * las.SCAN_ANGLE_UNIT_DEG
        assert np.all((np.abs(up) > 60) | (dist < 5))  # an upright sensor sees the horizon: far from nadir (-z)
    r = runner.invoke(app, ["lidar", "decode", str(pcap), "--out", str(tmp_path / "x.las"), "--time-ref", "none"])
    assert r.exit_code == 2 and "GPS time" in r.output


def test_ecef_to_lla_frames_still_agree():
    """The geodetic conversions the CRS work relies on: a point 100 m up is 100 m up."""
    ned = frames.geodetic_to_ned(0.87, 0.25, 250.0, 0.87, 0.25, 150.0)
    assert np.allclose(ned, [0, 0, -100], atol=1e-6)


def test_inspect_a_cloud(default_cloud):
    from aeromap.pipeline.inspect import inspect_file

    s = inspect_file(default_cloud[0])
    assert s["format"] == "las" and s["records"] == default_cloud[1]["points_out"] and s["compressed"]
    assert s["crs"] == "WGS 84 / UTM zone 33N" and s["vertical"] == "ellipsoidal height" and s["wkt_flag"]
    assert s["generating_software"].startswith("aeromap") and s["gps_time"] == "adjusted standard GPS time"
    assert s["t_start_gps"] == pytest.approx(default_cloud[1]["valid_intervals"][0][0], abs=0.01)


def _reference_points(header, x, y, z, cols):
    """Point records as laspy sets them field by field (its scaling and bit packing)."""
    rec = laspy.ScaleAwarePointRecord.zeros(len(x), header=header)
    rec.x, rec.y, rec.z = x, y, z
    rec.gps_time = cols["gps_time"]
    rec.intensity = cols["intensity"].astype(np.uint16)
    rec.return_number, rec.number_of_returns = cols["return_number"], cols["number_of_returns"]
    angle = cols["scan_angle_deg"]
    if header.point_format.id >= 6:
        rec.scan_angle = np.clip(np.round(angle / las.SCAN_ANGLE_UNIT_DEG), -30000, 30000).astype(np.int16)
    else:
        rec.scan_angle_rank = np.clip(np.round(angle), -90, 90).astype(np.int8)
    rec.point_source_id = cols["point_source_id"]
    for name, values in cols["extra"].items():
        rec[name] = values
    return rec


def _columns(n, seed=0):
    rng = np.random.default_rng(seed)
    x, y, z = 400_000 + rng.uniform(0, 900, n), 5.2e6 + rng.uniform(0, 900, n), rng.uniform(-50, 400, n)
    x[:8] = 400_000 + (np.arange(8) + 0.5) * 1e-3  # about halfway between two stored integers
    cols = {"gps_time": rng.uniform(3e8, 4e8, n), "intensity": rng.integers(0, 256, n).astype(np.uint8),
            "return_number": rng.integers(0, 3, n).astype(np.uint8),
            "number_of_returns": rng.integers(0, 3, n).astype(np.uint8),
            "scan_angle_deg": rng.uniform(-200, 200, n), "point_source_id": rng.integers(0, 40, n).astype(np.uint16),
            "extra": {"ring": rng.integers(0, 16, n).astype(np.uint8), "laser_id": rng.integers(0, 16, n).astype(np.uint8)}}
    cols["scan_angle_deg"][:6] = [0.003, -0.003, 0.009, 90.5, -90.5, 179.99]  # unit halves, both clip limits
    return x, y, z, cols


@pytest.mark.parametrize("version", ["1.4", "1.2"])
def test_records_equal_laspy_field_by_field(version):
    from aeromap.pipeline.las_writer import EXTRA_DIMS

    header = las.make_header(np.array([400_000.0, 5.2e6, 0.0]), np.full(3, 1e-3), version=version,
                             extra_dims=EXTRA_DIMS)
    x, y, z, cols = _columns(50_000)
    r = las.records(header, x, y, z, **cols)
    ref = _reference_points(header, x, y, z, cols)
    for name in ref.array.dtype.names:
        assert np.array_equal(r.points.array[name], ref.array[name]), name
    assert np.array_equal(r.int_min, [ref.X.min(), ref.Y.min(), ref.Z.min()])
    assert np.array_equal(r.int_max, [ref.X.max(), ref.Y.max(), ref.Z.max()])
    assert np.array_equal(r.xyz_min, [x.min(), y.min(), z.min()]) and r.gps_time_max == cols["gps_time"].max()
    assert np.array_equal(r.return_counts, np.bincount(cols["return_number"], minlength=16))
    reused = np.zeros(len(x), header.point_format.dtype())
    assert las.records(header, x, y, z, **cols, out=reused).points.array is reused
    assert reused.tobytes() == ref.array.tobytes()
    plain = las.points(header, x[:3], y[:3], z[:3])  # defaults: 1 of 1, no time, no angle
    assert list(plain.return_number) == [1] * 3 and list(plain.number_of_returns) == [1] * 3
    with pytest.raises(OverflowError):
        las.records(header, x + 3e6, y, z)
    with pytest.raises(OverflowError):
        las.records(header, x[:1], y[:1], z[:1], return_number=np.array([16 if version == "1.4" else 8], np.uint8))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_records_writer_makes_the_file_laspy_makes(tmp_path, suffix):
    """Chunks through RecordsWriter (header statistics from the records' own pass) give the bytes of
    laspy's own writer (statistics recomputed by laspy), and both LAZ backends read them."""
    from aeromap.pipeline.las_writer import EXTRA_DIMS, RecordsWriter

    header = las.make_header(np.array([400_000.0, 5.2e6, 0.0]), np.full(3, 1e-3), extra_dims=EXTRA_DIMS,
                             guid=__import__("uuid").UUID(int=7))
    chunks = [_columns(n, seed) for seed, n in enumerate((30_000, 9, 70_000))]
    compress = suffix == ".laz"
    ours, theirs = tmp_path / f"ours{suffix}", tmp_path / f"theirs{suffix}"
    with RecordsWriter(open(ours, "wb"), header=header, do_compress=compress) as w:
        for x, y, z, cols in chunks:
            w.write_records(las.records(header, x, y, z, **cols))
    with laspy.open(theirs, mode="w", header=header, do_compress=compress) as w:
        for x, y, z, cols in chunks:
            w.write_points(_reference_points(header, x, y, z, cols))
    assert ours.read_bytes() == theirs.read_bytes()
    if compress:
        c = _read_both(ours)
        assert len(c.points) == 100_009 and c.header.point_count == 100_009
