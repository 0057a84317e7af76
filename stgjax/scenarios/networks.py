"""SUMO networks made at run time with the ``eclipse-sumo`` wheel's ``netconvert``.

Plain-XML nodes and edges are written to a temporary folder, converted, and the
``.net.xml`` moved atomically into the cache, keyed by its inputs and the
SUMO version, so a network is built once per machine (and again if the cached
file is unreadable). ``digest`` identifies a network by its content without
netconvert's volatile header, so rebuilding one keeps the scenario cache valid.
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import tempfile
from pathlib import Path
from xml.etree import ElementTree

import sumo
import sumolib

from stgjax.core import atomic

SPEED_LIMIT = 80 / 3.6  # m/s
LANE_WIDTH = 3.2  # m
HIGHWAY_LENGTH = 1500.0  # m


def sumo_binary(name: str) -> str:
    """Path of a SUMO tool (``sumo``, ``netconvert``) inside the wheel."""
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():
        raise RuntimeError(f"{name} not found in the eclipse-sumo wheel at {path}")
    return str(path)


def sumo_version() -> str:
    """The SUMO version string of the installed wheel."""
    import libsumo

    return libsumo.getVersion()[1]


def _build(name: str, nodes: str, edges: str, connections: str, cache_dir: Path) -> Path:
    key = hashlib.sha256((nodes + edges + connections + sumo_version()).encode()).hexdigest()[:12]
    out = cache_dir / "networks" / f"{name}-{key}.net.xml"
    if out.exists() and readable(out):
        return out  # a truncated or corrupt file is rebuilt
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "n.nod.xml").write_text(nodes)
        (tmp / "e.edg.xml").write_text(edges)
        cmd = [
            sumo_binary("netconvert"),
            "--node-files", str(tmp / "n.nod.xml"),
            "--edge-files", str(tmp / "e.edg.xml"),
            "--output-file", str(tmp / "out.net.xml"),
            "--no-turnarounds", "true",
            "--default.lanewidth", str(LANE_WIDTH),
        ]  # fmt: skip
        if connections:
            (tmp / "c.con.xml").write_text(connections)
            cmd += ["--connection-files", str(tmp / "c.con.xml")]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"netconvert failed for {name}: {result.stderr.strip()}")
        with atomic.replacing(out) as partial:
            os.replace(tmp / "out.net.xml", partial)
    return out


def readable(net_file: Path) -> bool:
    """Whether ``net_file`` parses as XML with a ``<net>`` root."""
    try:
        return ElementTree.parse(net_file).getroot().tag == "net"
    except (ElementTree.ParseError, OSError):
        return False


def digest(net_file: str | Path) -> str:
    """A digest of a network's content, stable across rebuilds: XML comments
    (netconvert's header with its timestamp and temporary input paths) are
    left out."""
    text = Path(net_file).read_bytes()
    return hashlib.sha256(re.sub(rb"<!--.*?-->", b"", text, flags=re.DOTALL)).hexdigest()[:16]


def highway(cache_dir: Path, lanes: int = 3, length: float = HIGHWAY_LENGTH) -> Path:
    """A straight ``lanes``-lane highway along x, speed limit 80 km/h."""
    nodes = f"""<nodes>
  <node id="A" x="0" y="0" type="priority"/>
  <node id="B" x="{length}" y="0" type="priority"/>
</nodes>"""
    edges = f"""<edges>
  <edge id="hw" from="A" to="B" numLanes="{lanes}" speed="{SPEED_LIMIT:.4f}"/>
</edges>"""
    return _build("highway", nodes, edges, "", cache_dir)


def on_ramp(cache_dir: Path) -> Path:
    """A 2-lane highway with an on-ramp whose acceleration lane ends ~100 m after
    the merge point (edge ``acc``: 3 lanes, lane 0 the acceleration lane; the
    junction where the ramp meets the highway is ~65 m long, so ``acc`` starts
    at x ~ 338 m and ends at x ~ 436 m)."""
    nodes = """<nodes>
  <node id="W" x="0" y="0" type="priority"/>
  <node id="R" x="100" y="-30" type="priority"/>
  <node id="M" x="400" y="0" type="priority"/>
  <node id="E" x="440" y="0" type="priority"/>
  <node id="F" x="1200" y="0" type="priority"/>
</nodes>"""
    edges = f"""<edges>
  <edge id="main" from="W" to="M" numLanes="2" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="ramp" from="R" to="M" numLanes="1" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="acc" from="M" to="E" numLanes="3" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="out" from="E" to="F" numLanes="2" speed="{SPEED_LIMIT:.4f}"/>
</edges>"""
    connections = """<connections>
  <connection from="ramp" to="acc" fromLane="0" toLane="0"/>
  <connection from="main" to="acc" fromLane="0" toLane="1"/>
  <connection from="main" to="acc" fromLane="1" toLane="2"/>
  <connection from="acc" to="out" fromLane="1" toLane="0"/>
  <connection from="acc" to="out" fromLane="2" toLane="1"/>
</connections>"""
    return _build("onramp", nodes, edges, connections, cache_dir)


def off_ramp(cache_dir: Path) -> Path:
    """A 2-lane highway with an exit lane: edge ``dec`` (3 lanes, lane 0 the exit
    lane, reached by a lane change from lane 1) splits into the highway
    ``main2`` and the exit ``exit`` (50 km/h)."""
    nodes = """<nodes>
  <node id="W" x="0" y="0" type="priority"/>
  <node id="D" x="400" y="0" type="priority"/>
  <node id="S" x="550" y="0" type="priority"/>
  <node id="F" x="1200" y="0" type="priority"/>
  <node id="X" x="800" y="-80" type="priority"/>
</nodes>"""
    edges = f"""<edges>
  <edge id="main" from="W" to="D" numLanes="2" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="dec" from="D" to="S" numLanes="3" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="main2" from="S" to="F" numLanes="2" speed="{SPEED_LIMIT:.4f}"/>
  <edge id="exit" from="S" to="X" numLanes="1" speed="{50 / 3.6:.4f}"/>
</edges>"""
    connections = """<connections>
  <connection from="main" to="dec" fromLane="0" toLane="1"/>
  <connection from="main" to="dec" fromLane="1" toLane="2"/>
  <connection from="dec" to="main2" fromLane="1" toLane="0"/>
  <connection from="dec" to="main2" fromLane="2" toLane="1"/>
  <connection from="dec" to="exit" fromLane="0" toLane="0"/>
</connections>"""
    return _build("offramp", nodes, edges, connections, cache_dir)


def longest_route(net_file: str | Path) -> list[str]:
    """The longest shortest path between a source and a sink edge of a net
    (non-internal edges passenger cars may use): the drivable edge sequence.

    Raises:
      ValueError: unreadable net or no drivable route.
    """
    path = Path(net_file)
    if not path.is_file():
        raise ValueError(f"net_file={str(path)!r} does not exist")
    try:
        net = sumolib.net.readNet(str(path))
    except Exception as err:  # sumolib raises plain exceptions on bad XML
        raise ValueError(f"net_file={str(path)!r} is not a readable SUMO network: {err}") from None
    edges = [e for e in net.getEdges() if e.allows("passenger") and e.getFunction() != "internal"]
    sources = [e for e in edges if not any(i.allows("passenger") for i in e.getIncoming())]
    sinks = [e for e in edges if not any(o.allows("passenger") for o in e.getOutgoing())]
    sources, sinks = sources or edges, sinks or edges
    best, best_len = None, 0.0
    for a in sources:
        for b in sinks:
            route, cost = net.getShortestPath(a, b)
            if route and cost > best_len:
                best, best_len = route, cost
    if not best or best_len < 200.0:
        raise ValueError(
            f"net_file={str(path)!r} has no drivable edge sequence of at least 200 m for cars"
        )
    return [e.getID() for e in best]
