"""kb.robot.limits and kb.bounded: what an untrusted description may cost, and the child
process that runs the work, on the real robots and on issue 11's attacks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from kb.bounded import BoundedRunner
from kb.errors import BadInput, NotFound, PayloadTooLarge
from kb.robot.description import read_robot_description, robot_info
from kb.robot.limits import DescriptionLimits, check_chain_cost, check_xml_depth
from kb.robot.reasoning import closure
from kb.robot.srdl import parse_srdl
from kb.robot.urdf import read_urdf
from kb.robot.validate import validate_description
from kb.vocab import SRDL2_COMP
from tests.conftest import REPOSITORY, shared_file
from tests.live_server import alive
from tests.robot_fixtures import MOBILE, chain_urdf, nested_rdfxml, star_urdf, urdf

DEFAULTS = DescriptionLimits.from_settings()
REAL_ROBOTS = ["srdl/knowrob_indigo/PR2.owl", "srdl/knowrob_indigo/pioneer.owl",
               "srdl/knowrob_groovy/PR2.owl.in", "urdf/pr2.urdf", "urdf/ari.urdf", "urdf/baxter.urdf",
               "urdf/husky.urdf", "urdf/turtlebot3_burger.urdf", "urdf/turtlebot3_waffle.urdf"]


def limits(**changes) -> DescriptionLimits:
    return DescriptionLimits(**{**DEFAULTS.__dict__, **changes})


# -- the real robots are far inside every limit -------------------------------------------

@pytest.mark.parametrize("relative", REAL_ROBOTS)
def test_real_robots_pass_every_limit_and_the_chain_count_is_exact(relative):
    path = shared_file(relative)
    model = read_robot_description(path.read_bytes(), path.name)
    predicted = check_chain_cost(model.srdl, DEFAULTS)
    chain = {SRDL2_COMP.successorInKinematicChain, SRDL2_COMP.predecessorInKinematicChain}
    inferred = [triple for triple in closure(model.srdl) if triple[1] in chain]
    assert predicted == len(inferred)
    assert predicted * 8 < DEFAULTS.max_chain_closure


def test_the_pr2s_figures_behind_the_defaults():
    model = read_robot_description(shared_file("srdl/knowrob_indigo/PR2.owl").read_bytes(), "PR2.owl")
    assert (len(model.links), len(model.joints), len(model.srdl)) == (95, 94, 4415)
    assert max(len(model.chain(link)) for link in model.links) == 15
    assert check_chain_cost(model.srdl, DEFAULTS) == 6070


# -- XML nesting, before any parser builds a tree ---------------------------------------

@pytest.mark.parametrize("levels", [16_000, 100_000])
def test_deep_rdfxml_is_refused_by_the_depth_cap(levels):
    with pytest.raises(PayloadTooLarge) as refused:
        parse_srdl(nested_rdfxml(levels), "xml", base_iri="http://example.org/", max_bytes=10**8)
    assert refused.value.code == "xml_too_deep"
    assert "64" in refused.value.message and "ROBOEARTH_DESCRIPTION_MAX_XML_DEPTH" in refused.value.message


def test_the_depth_cap_counts_elements():
    check_xml_depth(b"<a>" * 64 + b"</a>" * 64, DEFAULTS)
    with pytest.raises(PayloadTooLarge, match="more than 64 deep"):
        check_xml_depth(b"<a>" * 65 + b"</a>" * 65, DEFAULTS)
    nested = (b'<robot name="r"><link name="a"><collision><geometry><box size="1 1 1">'
              + b"<x>" * 60 + b"</x>" * 60 + b"</box></geometry></collision></link></robot>")
    with pytest.raises(PayloadTooLarge) as refused:
        read_urdf(nested)
    assert refused.value.code == "xml_too_deep"


def test_the_depth_pass_resolves_no_entity():
    bomb = (b'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;">]>'
            b'<robot name="&b;"/>')
    with pytest.raises(BadInput) as refused:
        check_xml_depth(bomb, DEFAULTS)
    assert refused.value.code == "xml_entities_refused"
    external = b'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY e SYSTEM "file:///etc/passwd">]><robot name="&e;"/>'
    with pytest.raises(BadInput) as refused:
        read_urdf(external)
    assert refused.value.code == "xml_entities_refused"


# -- links, joints, triples, the chain, before reasoning ----------------------------------

def test_a_500_link_chain_is_refused_before_reasoning():
    model = read_urdf(chain_urdf(500), limits=limits(max_chain_depth=10**6, max_chain_closure=10**9))
    with pytest.raises(PayloadTooLarge) as refused:
        closure(model.srdl)
    assert refused.value.code == "chain_too_deep"
    assert "499 joints deep" in refused.value.message and "limit is 64" in refused.value.message
    with pytest.raises(PayloadTooLarge) as refused:
        closure(model.srdl, limits=limits(max_chain_depth=1000))
    assert refused.value.code == "chain_closure_too_large"


def test_a_urdfs_chain_is_measured_before_its_srdl_is_written():
    with pytest.raises(PayloadTooLarge) as refused:
        read_urdf(chain_urdf(500))
    assert refused.value.code == "chain_too_deep"
    assert "499 joints deep" in refused.value.message


def test_the_chain_is_measured_on_the_edges_not_the_model():
    # An SRDL that states the transitive property itself, over nodes that are no joints.
    lines = ["@prefix s: <http://knowrob.org/kb/srdl2-comp.owl#> ."]
    lines += [f"<http://x/n{n}> s:successorInKinematicChain <http://x/n{n + 1}> ." for n in range(400)]
    triples, _ = parse_srdl("\n".join(lines).encode(), "turtle", base_iri="http://x/", max_bytes=10**6)
    with pytest.raises(PayloadTooLarge, match="chain"):
        closure(triples)
    # And a cycle, for which the closure is a clique: the pair count refuses it.
    cycle = triples + [(triples[-1][2], SRDL2_COMP.successorInKinematicChain, triples[0][0])]
    with pytest.raises(PayloadTooLarge) as refused:
        closure(cycle, limits=limits(max_chain_depth=10**6))
    assert refused.value.code == "chain_closure_too_large"


def test_a_10000_link_star_is_refused_before_its_model_is_built():
    with pytest.raises(PayloadTooLarge) as refused:
        read_robot_description(star_urdf(10_000))
    assert refused.value.code == "too_many_links"
    assert "10000 links" in refused.value.message and "ROBOEARTH_DESCRIPTION_MAX_LINKS" in refused.value.message


def test_links_joints_and_triples_of_an_srdl_are_counted():
    from kb.robot.urdf import urdf_to_srdl

    data, model = urdf_to_srdl(chain_urdf(20))
    srdl = read_robot_description(data).srdl
    with pytest.raises(PayloadTooLarge) as refused:
        read_robot_description(data, description_limits=limits(max_links=10))
    assert refused.value.code == "too_many_links"
    with pytest.raises(PayloadTooLarge) as refused:
        read_robot_description(data, description_limits=limits(max_joints=10))
    assert refused.value.code == "too_many_joints"
    with pytest.raises(PayloadTooLarge) as refused:
        read_robot_description(data, description_limits=limits(max_triples=len(srdl) - 1))
    assert refused.value.code == "too_many_triples"
    assert len(read_robot_description(data, description_limits=limits(max_triples=len(srdl))).links) == 20


def test_the_validator_is_bounded_too():
    with pytest.raises(PayloadTooLarge):
        validate_description(chain_urdf(500), "chain.urdf")
    with pytest.raises(PayloadTooLarge):
        validate_description(nested_rdfxml(16_000), "deep.owl")


# -- numbers within 1 km -------------------------------------------------------------------

@pytest.mark.parametrize("xyz", ["0 0 1e308", "0 0 1000.5", "-2000 0 0"])
def test_urdf_numbers_beyond_1_km_are_refused(xyz):
    hostile = urdf(["base", "laser"], [{"name": "j", "parent": "base", "child": "laser", "xyz": xyz}])
    with pytest.raises(BadInput, match="beyond 1000") as refused:
        read_urdf(hostile)
    assert refused.value.code == "bad_urdf"


@pytest.mark.parametrize("attribute", ['<box size="1 1 5000"/>', '<cylinder radius="1e9" length="1"/>',
                                       '<mesh filename="m.stl" scale="1 1 1e300"/>'])
def test_urdf_sizes_and_scales_beyond_1_km_are_refused(attribute):
    hostile = urdf([("base", f"<collision><geometry>{attribute}</geometry></collision>")], [])
    with pytest.raises(BadInput, match="beyond 1000"):
        read_urdf(hostile)


def test_srdl_matrix_entries_beyond_1_km_are_refused():
    from kb.robot.urdf import urdf_to_srdl

    srdl, _ = urdf_to_srdl(MOBILE)
    hostile = srdl.replace(b">0.2</knowrob:m23>", b">1e308</knowrob:m23>", 1)
    assert hostile != srdl
    with pytest.raises(BadInput, match="beyond 1000") as refused:
        read_robot_description(hostile)
    assert refused.value.code == "bad_srdl"
    assert robot_info(read_robot_description(srdl)).laser.height == pytest.approx(0.25)


# -- the child process ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def runner():
    return BoundedRunner(time_limit=60.0, memory_limit_mib=500, concurrency=2, what="the test work")


def test_the_child_answers_and_raises_as_the_function_does(runner):
    assert runner.run(os.getpid) != os.getpid()
    model = runner.run(read_robot_description, MOBILE)
    assert robot_info(model).laser.height == pytest.approx(0.25)
    with pytest.raises(NotFound, match="nope") as raised:
        runner.run(_raise_not_found, "nope")
    assert raised.value.code == "not_found"


def test_the_child_is_killed_at_the_time_limit():
    hasty = BoundedRunner(time_limit=1.0, memory_limit_mib=0, concurrency=1, what="the test work",
                          time_setting="setting T")
    with pytest.raises(PayloadTooLarge, match=r"time limit of 1 s \(setting T\)") as refused:
        hasty.run(time.sleep, 60)
    assert refused.value.code == "time_limit" and refused.value.status == 413
    assert hasty.killed == 1


def test_the_child_is_killed_at_the_memory_limit():
    patient = BoundedRunner(time_limit=120, memory_limit_mib=200, concurrency=1, what="the test work",
                            memory_setting="setting M")
    with pytest.raises(PayloadTooLarge, match=r"memory limit of 200 MiB \(setting M\)") as refused:
        patient.run(_hold_memory, 600)
    assert refused.value.code == "memory_limit"


def test_a_busy_runner_refuses_with_retry_after():
    import threading

    from kb.errors import ServiceBusy

    single = BoundedRunner(time_limit=1.0, memory_limit_mib=0, concurrency=1, what="the test work")
    started, release = threading.Event(), threading.Event()
    # The one slot held as a job would hold it, for as long as the test says.
    holder = threading.Thread(target=lambda: (single._slots.acquire(), started.set(), release.wait(),
                                              single._slots.release()))
    holder.start()
    started.wait()
    with pytest.raises(ServiceBusy) as busy:
        single.run(os.getpid)
    release.set()
    holder.join()
    assert busy.value.status == 503 and busy.value.retry_after == 1.0
    assert "1 children were busy with the test work for 1 s" in busy.value.message
    assert single.run(os.getpid) != os.getpid()  # free again


_ORPHAN = """
import sys, time
from kb.bounded import BoundedRunner

def main():
    runner = BoundedRunner(time_limit=60, memory_limit_mib=0, concurrency=1)
    runner.run(time.sleep, 60)

if __name__ == "__main__":
    main()
"""


def test_a_child_dies_with_the_server_that_started_it(tmp_path):
    script = tmp_path / "server.py"
    script.write_text(_ORPHAN)
    server = subprocess.Popen([sys.executable, str(script)], cwd=REPOSITORY,
                              env={**os.environ, "PYTHONPATH": str(REPOSITORY)})
    try:
        sleeper = _wait_for_grandchild(server.pid)
        server.send_signal(signal.SIGKILL)
        server.wait()
        deadline = time.monotonic() + 10
        while alive(sleeper) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(sleeper), "the child outlived the server that started it"
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()


def _wait_for_grandchild(pid: int) -> int:
    from tests.live_server import descendants

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        # The server's children: the forkserver and multiprocessing's resource tracker; the
        # work runs in a child of the forkserver.
        for child in descendants(pid):
            if _parent(child) != pid:
                return child
        time.sleep(0.05)
    raise AssertionError("the work's child process never started")


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as stat:
        return int(stat.read().rsplit(")", 1)[1].split()[1])


def _raise_not_found(message: str) -> None:
    raise NotFound(message)


def _hold_memory(mib: int) -> int:
    held = bytearray(b"\x01" * (mib * 2**20))  # written, so resident
    time.sleep(120)
    return len(held)
