"""Tiny hand-made robot descriptions whose answers can be worked out on paper."""

from __future__ import annotations


def urdf(links, joints, name="tiny", extra="") -> bytes:
    """A URDF with ``links`` (name or (name, collision xml)) and ``joints`` (dicts)."""
    parts = [f'<?xml version="1.0"?>\n<robot name="{name}">']
    for link in links:
        link_name, body = (link, "") if isinstance(link, str) else link
        parts.append(f'  <link name="{link_name}">{body}</link>')
    for joint in joints:
        joint = {"type": "fixed", "xyz": "0 0 0", "rpy": "0 0 0", **joint}
        body = f'<parent link="{joint["parent"]}"/><child link="{joint["child"]}"/>'
        body += f'<origin xyz="{joint["xyz"]}" rpy="{joint["rpy"]}"/>'
        if "axis" in joint:
            body += f'<axis xyz="{joint["axis"]}"/>'
        if "limit" in joint:
            lower, upper = joint["limit"]
            body += f'<limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/>'
        parts.append(f'  <joint name="{joint["name"]}" type="{joint["type"]}">{body}</joint>')
    parts.append(extra)
    parts.append("</robot>\n")
    return "\n".join(parts).encode()


def box(size="0.2 0.2 0.2", xyz="0 0 0", rpy="0 0 0") -> str:
    return (f'<collision><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<geometry><box size="{size}"/></geometry></collision>')


HALF_PI = "1.5707963267948966"

#: base -> (fixed, xyz 0 0 1, rpy pi/2 pi/2 0) -> mount -> (fixed, xyz 0.5 0 0) -> laser.
#: URDF's R = Rz(0)·Ry(pi/2)·Rx(pi/2) sends x to (0, 0, -1): the laser is at (0, 0, 0.5).
#: The wrong order Rx·Ry·Rz would send x to (0, 1, 0) and put it at (0, 0.5, 1.0).
ROTATED = urdf(
    ["base_footprint", "mount", "laser"],
    [{"name": "mount_joint", "parent": "base_footprint", "child": "mount", "xyz": "0 0 1",
      "rpy": f"{HALF_PI} {HALF_PI} 0"},
     {"name": "laser_joint", "parent": "mount", "child": "laser", "xyz": "0.5 0 0"}],
    name="rotated")

#: A small mobile robot: a 0.4 x 0.4 x 0.2 box body 0.05 m above the floor, a laser at
#: 0.25 m, a mast on a prismatic joint (0..0.5 m) with a 0.1 m cube at 1.0 m.
MOBILE = urdf(
    ["base_footprint", ("base_link", box("0.4 0.4 0.2", xyz="0 0 0.1")), "base_laser_link",
     ("mast", box("0.1 0.1 0.1"))],
    [{"name": "base_joint", "parent": "base_footprint", "child": "base_link", "xyz": "0 0 0.05"},
     {"name": "base_laser_joint", "parent": "base_link", "child": "base_laser_link", "xyz": "0.15 0 0.2"},
     {"name": "mast_joint", "type": "prismatic", "parent": "base_link", "child": "mast",
      "xyz": "0 0 0.95", "axis": "0 0 1", "limit": (0, 0.5)}],
    name="mobile")


# -- hostile descriptions (issue 11's attacks) ------------------------------------------

def chain_urdf(links: int) -> bytes:
    """One kinematic chain of ``links`` links ending in a laser (500: about 70 KB, a million
    inferred triples)."""
    names = [f"l{number}" for number in range(links - 1)] + ["base_laser"]
    return urdf(names, [{"name": f"j{number}", "parent": names[number - 1], "child": names[number],
                         "xyz": "0 0 0.01"} for number in range(1, links)], name="chain")


def star_urdf(links: int) -> bytes:
    """``links`` links, every one but the root on a joint of its own to the root."""
    names = [f"l{number}" for number in range(links)]
    return urdf(names, [{"name": f"j{number}", "parent": "l0", "child": names[number]}
                        for number in range(1, links)], name="star")


def nested_rdfxml(levels: int) -> bytes:
    """``levels`` nested ``rdf:Description`` elements, each inside a property of the one
    above (16,000 levels: 768 KB; pyoxigraph's parse time grows with the square of it)."""
    opening = b"<rdf:Description><ex:p>" * levels
    closing = b"</ex:p></rdf:Description>" * levels
    return (b'<?xml version="1.0"?>\n<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" '
            b'xmlns:ex="http://example.org/ns#"><rdf:Description rdf:about="http://example.org/top"><ex:p>'
            + opening + b"<rdf:Description/>" + closing + b"</ex:p></rdf:Description></rdf:RDF>\n")
