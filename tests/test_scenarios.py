"""Real SUMO scenarios through libsumo on small networks."""

import os
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

import stgjax
from stgjax import scenarios
from stgjax.core import frenet
from stgjax.scenarios import convert, networks, simulate

pytestmark = pytest.mark.slow  # real SUMO runs


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def medium(cache):
    return scenarios.traffic("medium", 6, seed=3, cache_path=cache, progress=False)


def actor_counts(batch):
    return np.asarray(batch.actor_valid).any(axis=1).sum(axis=1)


@pytest.mark.parametrize("density", ["low", "high"])
def test_actor_counts_fall_in_range(cache, density):
    batch = scenarios.traffic(density, 4, seed=1, cache_path=cache, progress=False)
    lo, hi, _ = scenarios.DENSITIES[density]
    counts = actor_counts(batch)
    assert np.all((counts >= lo) & (counts <= hi)), counts


def test_shapes_masks_and_contract(medium):
    n, a = 6, 24
    chex.assert_shape(medium.ego, (n, 4))
    chex.assert_shape(
        [medium.actors, medium.actor_valid, medium.recorded],
        [(n, 51, a, 2), (n, 51, a), (n, 51, 2)],
    )
    chex.assert_type([medium.actor_valid, medium.ego], [bool, np.float32])
    counts = actor_counts(medium)
    assert np.all((counts >= 10) & (counts <= 14))
    valid = np.asarray(medium.actor_valid)
    # empty slots hold zeros, used slots come first
    assert np.all(np.asarray(medium.actors)[~valid] == 0)
    assert np.all(np.diff(valid.any(axis=1).astype(int), axis=1) <= 0)
    medium.validate()
    items = medium.info["items"]
    assert len(items) == n and dict(items[0])["density"] == "medium"


def test_seed_reproducibility(cache, medium, tmp_path):
    nowhere = tmp_path / "no-cache"
    again = scenarios.traffic("medium", 6, seed=3, cache_path=nowhere, cache=False, progress=False)
    assert not nowhere.exists()  # cache=False writes nothing, not even the network
    for a, b in zip(jax.tree.leaves(medium), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    other = scenarios.traffic("medium", 6, seed=4, cache_path=cache, progress=False)
    assert not np.array_equal(np.asarray(other.ego), np.asarray(medium.ego))


def test_positions_agree_with_speeds(medium):
    s = np.asarray(medium.actors[..., 0])
    v = np.asarray(medium.actor_speed)
    ok = np.asarray(medium.actor_valid)
    both = ok[:, 1:] & ok[:, :-1]
    # SUMO's Euler update: s_{k+1} = s_k + v_{k+1} dt (straight road: no lateral coupling)
    fd = (s[:, 1:] - s[:, :-1]) / 0.1
    err = np.abs(fd - v[:, 1:])[both]
    assert np.percentile(err, 99) < 0.05 and err.size > 100
    # so a SUMO speed is the mean over the step before it: the scenarios say so
    assert not np.any(np.asarray(medium.instantaneous))


def highway_raw(cache, seed=5):
    net = networks.highway(Path(cache))
    job = simulate.Job(str(net), ("hw",), 3000.0, 2, 24, 4, seed, 24, networks.sumo_binary("sumo"))
    out = simulate.run(job)
    assert out["error"] is None
    return str(net), out["scenarios"]


def test_frenet_matches_sumo_lane_position_and_bumper_shift(cache):
    net, raw = highway_raw(cache)
    arrays = convert.to_frenet_arrays(raw, net, 24)
    n_straight = 0
    for i, r in enumerate(raw):
        length = r["ego_size"][0]
        lanes = np.asarray([int(x.split("_")[-1]) for x in r["ego_lanes"]])
        ref = int(r["ego_lane"].split("_")[-1])
        s, d = arrays["sl2015"][i, :, 0], arrays["sl2015"][i, :, 1]
        # s of the centre = SUMO's lane position of the front bumper minus half a length;
        # SUMO scales lane positions by length / geometric length, the length being
        # rounded to 1 cm in the .net.xml: a relative difference up to 1e-5
        np.testing.assert_allclose(s, r["ego_lane_pos"] - length / 2, rtol=1e-5, atol=2e-3)
        # SUMO's lateral offset is the front bumper's; while the vehicle is angled in a
        # lane change the centre sits (L / 2) sin(angle) off it, so compare straight runs
        lat = r["ego_lat_pos"]
        straight = np.abs(np.gradient(lat)) < 1e-9
        n_straight += straight.sum()
        want = lat + (lanes - ref) * 3.2
        np.testing.assert_allclose(d[straight], want[straight], atol=2e-3)
    assert n_straight > 10


def test_sl2015_starts_at_the_ego_state(medium):
    np.testing.assert_allclose(medium.recorded[:, 0], medium.ego[:, :2], atol=1e-6)


CURVED_NODES = """<nodes><node id="A" x="0" y="0"/><node id="B" x="600" y="250"/></nodes>"""
CURVED_EDGES = """<edges><edge id="c" from="A" to="B" numLanes="2" speed="22.2"
  shape="0,0 150,10 300,50 450,130 600,250"/></edges>"""


def test_curved_network_actors_lie_on_their_lanes(tmp_path):
    (tmp_path / "n.nod.xml").write_text(CURVED_NODES)
    (tmp_path / "e.edg.xml").write_text(CURVED_EDGES)
    net = tmp_path / "curved.net.xml"
    subprocess.run(
        [networks.sumo_binary("netconvert"), "-n", str(tmp_path / "n.nod.xml"),
         "-e", str(tmp_path / "e.edg.xml"), "-o", str(net)],
        check=True, capture_output=True,
    )  # fmt: skip
    job = simulate.Job(str(net), ("c",), 2500.0, 1, 24, 3, 2, 24, networks.sumo_binary("sumo"))
    raw = simulate.run(job)["scenarios"]
    assert raw
    arrays = convert.to_frenet_arrays(raw, str(net), 24)
    batch = convert.assemble(arrays, [{}] * len(raw))
    import sumolib

    lane_shapes = [
        np.asarray(lane.getShape())
        for lane in sumolib.net.readNet(str(net)).getEdge("c").getLanes()
    ]
    for i, r in enumerate(raw):
        one = stgjax.index(batch, i)
        valid = np.asarray(one.actor_valid)
        n = r["actors_xy"].shape[1]
        xy = np.asarray(frenet.to_cartesian(one.actors[:, :n], one.reference_path))
        ok = valid[:, :n]
        np.testing.assert_allclose(xy[ok], r["actors_xy"][ok], atol=0.05)
        # and on the road: within a lane width of some lane's centreline
        pts = r["actors_xy"][ok]
        dense = np.concatenate(
            [np.linspace(s[j], s[j + 1], 200) for s in lane_shapes for j in range(len(s) - 1)]
        )
        dist = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=-1), axis=1)
        assert np.all(dist < 1.7)


def test_corrupt_and_truncated_cache_files_are_regenerated(cache, medium):
    files = sorted((Path(cache) / "traffic").glob("medium-s3-c0-*.npz"))
    assert len(files) == 1
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])  # an interrupted write
    again = scenarios.traffic("medium", 6, seed=3, cache_path=cache, progress=False)
    np.testing.assert_array_equal(again.actors, medium.actors)
    assert files[0].read_bytes() == data  # rewritten whole
    files[0].write_bytes(b"garbage")
    again = scenarios.traffic("medium", 6, seed=3, cache_path=cache, progress=False)
    np.testing.assert_array_equal(again.ego, medium.ego)
    assert not list((Path(cache) / "traffic").glob("*.part*"))


def test_cli_inspect_and_generate(cache):
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "stgjax.scenarios"]
    out = subprocess.run(
        cmd + ["inspect", "--cache", str(cache)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert "medium" in out.stdout and str(cache) in out.stdout
    bad = subprocess.run(
        cmd + ["generate", "--densities", "rush", "--cache", str(cache)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert bad.returncode != 0
    assert "--densities" in bad.stderr and "rush" in bad.stderr


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(density="rush", n=1), "density"),
        (dict(density="low", n=0), "n=0"),
        (dict(density="low", n=1, net_file="/nonexistent.net.xml"), "does not exist"),
    ],
)
def test_bad_input(cache, kw, match):
    with pytest.raises(ValueError, match=match):
        scenarios.traffic(cache_path=cache, progress=False, **kw)


def test_unreadable_and_routeless_nets(tmp_path):
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge")
    with pytest.raises(ValueError, match="readable"):
        scenarios.traffic("low", 1, net_file=bad, cache_path=tmp_path)
    (tmp_path / "n.nod.xml").write_text(
        '<nodes><node id="A" x="0" y="0"/><node id="B" x="50" y="0"/></nodes>'
    )
    (tmp_path / "e.edg.xml").write_text('<edges><edge id="e" from="A" to="B"/></edges>')
    short = tmp_path / "short.net.xml"
    subprocess.run(
        [
            networks.sumo_binary("netconvert"),
            "-n",
            str(tmp_path / "n.nod.xml"),
            "-e",
            str(tmp_path / "e.edg.xml"),
            "-o",
            str(short),
        ],
        check=True,
        capture_output=True,
    )
    with pytest.raises(ValueError, match="no drivable"):
        scenarios.traffic("low", 1, net_file=short, cache_path=tmp_path)


def test_network_digest_is_stable_across_rebuilds(tmp_path):
    a, b = networks.highway(tmp_path / "a"), networks.highway(tmp_path / "b")
    assert a.read_bytes() != b.read_bytes()  # netconvert's timestamp and temporary paths
    assert networks.digest(a) == networks.digest(b)
    other = networks.highway(tmp_path / "c", lanes=2)
    assert networks.digest(other) != networks.digest(a)


def test_corrupt_cached_network_is_rebuilt(tmp_path):
    net = networks.highway(tmp_path)
    want = networks.digest(net)
    data = net.read_bytes()
    net.write_bytes(data[: len(data) // 3])  # an interrupted copy
    assert not networks.readable(net)
    again = networks.highway(tmp_path)
    assert again == net and networks.readable(net) and networks.digest(net) == want


def _generate(cache, *extra, **kw):
    cmd = [sys.executable, "-m", "stgjax.scenarios", "generate", "--density", "low", "--n", "1"]
    return subprocess.Popen(
        [*cmd, "--cache", str(cache), "--workers", "1", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )  # fmt: skip


def test_concurrent_generate_leaves_one_set_of_chunks(tmp_path):
    procs = [_generate(tmp_path) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    chunks = sorted((tmp_path / "traffic").glob("*.npz"))
    assert len(chunks) == 1, chunks
    assert len(list((tmp_path / "networks").glob("*.net.xml"))) == 1
    assert not list(tmp_path.rglob("*.part*"))
    assert scenarios.inspect(tmp_path)["low"]["n"] == 25  # one SUMO run's chunk, counted once


def _children_running(parent: int, name: str) -> list[int]:
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(
                line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line
            )
            cmdline = (status.parent / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if int(fields.get("PPid", "0")) == parent and name in cmdline:
            found.append(int(status.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_sigterm_ends_the_sumo_children_and_removes_the_temporary_folder(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = _generate(tmp_path / "cache", env=dict(os.environ, TMPDIR=str(tmp)))
    deadline = time.monotonic() + 300
    children: list[int] = []
    while not children and time.monotonic() < deadline and proc.poll() is None:
        children = _children_running(proc.pid, "simulate.py")
        time.sleep(0.1)
    assert children, "no SUMO run started"
    proc.terminate()
    proc.communicate(timeout=60)
    assert proc.returncode != 0
    time.sleep(1.0)
    assert not [c for c in children if Path(f"/proc/{c}").exists()]
    assert not list(tmp.iterdir())  # the run's temporary folder is gone


def test_a_moved_cache_still_names_its_network(cache, medium, tmp_path):
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(cache, moved)
    again = scenarios.traffic("medium", 6, seed=3, cache_path=moved, progress=False)
    chex.assert_trees_all_equal(again.actors, medium.actors)  # the same scenarios
    for i in range(6):
        net = Path(dict(stgjax.index(again, i).meta)["net_file"])
        assert net.is_file() and moved in net.parents
