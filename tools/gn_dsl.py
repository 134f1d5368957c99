"""A small expression DSL that writes geometry-node trees.

Template shapes are written as ordinary Python arithmetic on parameter
expressions (`leg_high - 0.03`); every operation on a non-constant becomes a
Math node, constants are folded in Python. Parts (boxes, cylinders, tube
segments, rounded slabs) become mesh primitive nodes with transforms, so the
resulting node group is a live, editable template: the constraints (legs placed
from the top's size, symmetry) are wired into the tree itself.

Build-time only (tools/), never shipped or imported by the add-on.
"""
from __future__ import annotations

import math
from typing import Sequence, Union

import bpy

Num = Union[float, int, "Ex"]


class Ex:
    """A scalar value in the node tree: a float socket of some node."""

    def __init__(self, g: "Graph", socket):
        self.g = g
        self.socket = socket

    def _op(self, op, other=None, swap=False):
        return self.g.math(op, other, self) if swap else self.g.math(op, self, other)

    __add__ = lambda s, o: s.g.add(s, o)
    __radd__ = lambda s, o: s.g.add(o, s)
    __sub__ = lambda s, o: s.g.sub(s, o)
    __rsub__ = lambda s, o: s.g.sub(o, s)
    __mul__ = lambda s, o: s.g.mul(s, o)
    __rmul__ = lambda s, o: s.g.mul(o, s)
    __truediv__ = lambda s, o: s.g.div(s, o)
    __rtruediv__ = lambda s, o: s.g.div(o, s)
    __neg__ = lambda s: s.g.mul(s, -1.0)


def _is_const(v) -> bool:
    return not isinstance(v, Ex)


class Graph:
    """Builds one geometry-node group."""

    def __init__(self, name: str):
        old = bpy.data.node_groups.get(name)
        if old is not None:
            bpy.data.node_groups.remove(old)
        self.ng = bpy.data.node_groups.new(name, "GeometryNodeTree")
        self.ng.is_modifier = True
        self.nodes = self.ng.nodes
        self.links = self.ng.links
        self.gin = self.nodes.new("NodeGroupInput")
        self.gout = self.nodes.new("NodeGroupOutput")
        self.ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        self.params: dict[str, Ex] = {}
        self._col = 0
        self._row = 0

    # -- layout: keep the tree readable for a user who opens it
    def _place(self, node, col_step=0):
        node.location = (self._col * 220.0, -self._row * 60.0)
        self._row += 1
        if self._row > 40:
            self._row = 0
            self._col += 1
        return node

    def new(self, idname: str):
        return self._place(self.nodes.new(idname))

    # -- inputs
    def param(self, name: str, default: float, lo: float, hi: float, kind: str, description: str = "") -> Ex:
        sock = self.ng.interface.new_socket(name, in_out="INPUT", socket_type="NodeSocketFloat")
        sock.subtype = "ANGLE" if kind == "angle" else "DISTANCE"
        conv = math.radians if kind == "angle" else float
        sock.default_value = conv(default)
        sock.min_value = conv(lo)
        sock.max_value = conv(hi)
        sock.description = description
        ex = Ex(self, self.gin.outputs[name])
        self.params[name] = ex
        return ex

    # -- scalar maths with constant folding
    def math(self, op: str, a: Num, b: Num | None = None) -> Ex:
        n = self.new("ShaderNodeMath")
        n.operation = op
        self.set(n.inputs[0], a)
        if b is not None:
            self.set(n.inputs[1], b)
        return Ex(self, n.outputs[0])

    def add(self, a, b):
        if _is_const(a) and _is_const(b):
            return a + b
        if _is_const(a) and a == 0:
            return b
        if _is_const(b) and b == 0:
            return a
        return self.math("ADD", a, b)

    def sub(self, a, b):
        if _is_const(a) and _is_const(b):
            return a - b
        if _is_const(b) and b == 0:
            return a
        return self.math("SUBTRACT", a, b)

    def mul(self, a, b):
        if _is_const(a) and _is_const(b):
            return a * b
        if (_is_const(a) and a == 1):
            return b
        if (_is_const(b) and b == 1):
            return a
        return self.math("MULTIPLY", a, b)

    def div(self, a, b):
        if _is_const(a) and _is_const(b):
            return a / b
        return self.math("DIVIDE", a, b)

    def fn(self, op: str, a: Num, b: Num | None = None) -> Num:
        """sin/cos/tan/sqrt/max/min... folded when constant."""
        if _is_const(a) and (b is None or _is_const(b)):
            py = {"SINE": math.sin, "COSINE": math.cos, "TANGENT": math.tan, "SQRT": math.sqrt,
                  "MAXIMUM": max, "MINIMUM": min, "ARCTAN2": math.atan2}[op]
            return py(a) if b is None else py(a, b)
        return self.math(op, a, b)

    def set(self, socket, value):
        if isinstance(value, Ex):
            self.links.new(value.socket, socket)
        elif hasattr(value, "is_output") if not isinstance(value, (int, float, tuple, list)) else False:
            self.links.new(value, socket)
        else:
            socket.default_value = value

    def vec(self, xyz: Sequence[Num]):
        """A vector: a tuple if constant, else a Combine XYZ output socket."""
        if all(_is_const(c) for c in xyz):
            return tuple(float(c) for c in xyz)
        n = self.new("ShaderNodeCombineXYZ")
        for s, c in zip(n.inputs, xyz):
            self.set(s, c)
        return n.outputs[0]

    def setv(self, socket, value):
        if isinstance(value, tuple):
            socket.default_value = value
        else:
            self.links.new(value, socket)

    # -- geometry
    def transform(self, geom, translation=(0.0, 0.0, 0.0), rotation=None):
        """Rotate (an Euler triple of Num, radians, or a rotation socket) then translate."""
        n = self.new("GeometryNodeTransform")
        self.links.new(geom, n.inputs["Geometry"])
        self.setv(n.inputs["Translation"], self.vec(translation))
        if rotation is not None:
            if isinstance(rotation, (tuple, list)):
                if all(_is_const(c) for c in rotation):
                    n.inputs["Rotation"].default_value = tuple(float(c) for c in rotation)
                else:
                    e = self.new("FunctionNodeEulerToRotation")
                    self.setv(e.inputs[0], self.vec(rotation))
                    self.links.new(e.outputs[0], n.inputs["Rotation"])
            else:
                self.links.new(rotation, n.inputs["Rotation"])
        return n.outputs[0]

    def material(self, geom, mat: "bpy.types.Material"):
        n = self.new("GeometryNodeSetMaterial")
        self.links.new(geom, n.inputs["Geometry"])
        n.inputs["Material"].default_value = mat
        return n.outputs[0]

    def join(self, geoms):
        n = self.new("GeometryNodeJoinGeometry")
        for g in geoms:
            self.links.new(g, n.inputs[0])
        return n.outputs[0]

    def box(self, size: Sequence[Num], center: Sequence[Num], mat=None, rotation=None):
        n = self.new("GeometryNodeMeshCube")
        self.setv(n.inputs["Size"], self.vec(size))
        g = self.transform(n.outputs["Mesh"], center, rotation)
        return self.material(g, mat) if mat else g

    def cylinder(self, radius: Num, depth: Num, center: Sequence[Num], mat=None, rotation=None,
                 radius_bottom: Num | None = None, vertices: int = 16):
        """Axis along local Z, centred. With radius_bottom: a cone (radius = top)."""
        if radius_bottom is None:
            n = self.new("GeometryNodeMeshCylinder")
            self.set(n.inputs["Radius"], radius)
        else:
            n = self.new("GeometryNodeMeshCone")
            self.set(n.inputs["Radius Top"], radius)
            self.set(n.inputs["Radius Bottom"], radius_bottom)
        n.inputs["Vertices"].default_value = vertices
        self.set(n.inputs["Depth"], depth)
        mesh = n.outputs["Mesh"]
        if radius_bottom is not None:  # the Cone primitive spans z in [0, depth]: centre it
            mesh = self.transform(mesh, (0.0, 0.0, self.mul(depth, -0.5)))
        g = self.transform(mesh, center, rotation)
        return self.material(g, mat) if mat else g

    def sphere(self, radius: Num, center, mat=None):
        n = self.new("GeometryNodeMeshUVSphere")
        n.inputs["Segments"].default_value = 12
        n.inputs["Rings"].default_value = 6
        self.set(n.inputs["Radius"], radius)
        g = self.transform(n.outputs["Mesh"], center)
        return self.material(g, mat) if mat else g

    def segment(self, p0: Sequence[Num], p1: Sequence[Num], radius: Num, mat=None, square=False):
        """A round tube (or square bar) from p0 to p1."""
        d = [self.sub(b, a) for a, b in zip(p0, p1)]
        length = self.fn("SQRT", self.add(self.add(self.mul(d[0], d[0]), self.mul(d[1], d[1])), self.mul(d[2], d[2])))
        mid = [self.mul(self.add(a, b), 0.5) for a, b in zip(p0, p1)]
        align = self.new("FunctionNodeAlignRotationToVector")
        align.axis = "Z"
        self.setv(align.inputs["Vector"], self.vec(d) if not all(_is_const(c) for c in d) else tuple(float(c) for c in d))
        rot = align.outputs[0]
        if square:
            return self.box((self.mul(radius, 2.0), self.mul(radius, 2.0), length), mid, mat, rot)
        return self.cylinder(radius, length, mid, mat, rot, vertices=12)

    def rounded_slab(self, size_x: Num, size_y: Num, thickness: Num, radius: Num, center_bottom, mat=None,
                     rotation=None, count: int = 6):
        """A slab with filleted corners: footprint size_x * size_y, extruded up by thickness from
        its bottom face; `rotation` is applied about the bottom-face centre before translation."""
        q = self.new("GeometryNodeCurvePrimitiveQuadrilateral")
        self.set(q.inputs["Width"], size_x)
        self.set(q.inputs["Height"], size_y)
        f = self.new("GeometryNodeFilletCurve")
        self.links.new(q.outputs[0], f.inputs["Curve"])
        self.set(f.inputs["Radius"], radius)
        f.inputs["Mode"].default_value = "Poly"
        f.inputs["Count"].default_value = count
        fill = self.new("GeometryNodeFillCurve")
        self.links.new(f.outputs[0], fill.inputs["Curve"])
        ext = self.new("GeometryNodeExtrudeMesh")
        self.links.new(fill.outputs[0], ext.inputs["Mesh"])
        # Offset is an implicit field (the normal) unless linked: always link a vector node.
        off = self.new("ShaderNodeCombineXYZ")
        self.set(off.inputs["Z"], thickness)
        self.links.new(off.outputs[0], ext.inputs["Offset"])
        ext.inputs["Offset Scale"].default_value = 1.0
        # Extruding faces moves them up and leaves the bottom open: the filled
        # outline closes it.
        both = self.join([fill.outputs[0], ext.outputs["Mesh"]])
        g = self.transform(both, center_bottom, rotation)
        return self.material(g, mat) if mat else g

    def output(self, geom):
        tri = self.new("GeometryNodeTriangulate")
        self.links.new(geom, tri.inputs["Mesh"])
        self.links.new(tri.outputs[0], self.gout.inputs["Geometry"])
        return self.ng
