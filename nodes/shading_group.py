"""The "IsoSR Shading" compositor node group: isosr_addon.shading.shade rebuilt from Blender 5.0 compositor nodes.

Inputs: View Normal (camera space), AO, Alpha (coverage), Depth (passed through for the user's own effects) and the
shading parameters; outputs: Image = [(ambient + diffuse |n.l|) colour + specular max(r.v, 0)^shininess] x
(strength AO + 1 - strength) blended over Background by Alpha, and Alpha. A test renders it and compares the pixels
with the Python function on the same passes.
"""
from __future__ import annotations

from ..isosr_addon.shading import DEFAULT_BACKGROUND, Shading

GROUP_NAME = "IsoSR Shading"
_S = Shading()
# (name, socket type, default) of the parameter inputs; defaults are isosr_addon.shading's
PARAMETERS = (
    ("Color", "NodeSocketColor", (*_S.color, 1.0)),
    ("Ambient", "NodeSocketFloat", _S.ambient),
    ("Diffuse", "NodeSocketFloat", _S.diffuse),
    ("Specular", "NodeSocketFloat", _S.specular),
    ("Shininess", "NodeSocketFloat", _S.shininess),
    ("AO Strength", "NodeSocketFloat", _S.ao_strength),
    ("Light Direction", "NodeSocketVector", _S.light_dir),
    ("Background", "NodeSocketColor", (*DEFAULT_BACKGROUND, 1.0)),
)
PASSES = (("View Normal", "NodeSocketVector", (0.0, 0.0, 1.0)), ("AO", "NodeSocketFloat", 1.0),
          ("Alpha", "NodeSocketFloat", 1.0), ("Depth", "NodeSocketFloat", 0.0))


class _Builder:
    """Small helpers to place math nodes in a compositor tree."""

    def __init__(self, tree):
        self.tree, self.x = tree, 0

    def node(self, kind, **props):
        n = self.tree.nodes.new(kind)
        for k, v in props.items():
            setattr(n, k, v)
        n.location = (self.x, 0)
        self.x += 160
        return n

    def link(self, out, inp):
        self.tree.links.new(out, inp)

    def math(self, op, a, b=None, c=None):
        n = self.node("ShaderNodeMath", operation=op)
        for i, v in enumerate((a, b, c)):
            if v is None:
                continue
            if isinstance(v, (int, float)):
                n.inputs[i].default_value = v
            else:
                self.link(v, n.inputs[i])
        return n.outputs[0]

    def vmath(self, op, a, b=None, scale=None):
        n = self.node("ShaderNodeVectorMath", operation=op)
        self.link(a, n.inputs[0])
        if b is not None:
            self.link(b, n.inputs[1])
        if scale is not None:
            self.link(scale, n.inputs["Scale"])
        return n.outputs["Value"] if op in ("DOT_PRODUCT", "LENGTH") else n.outputs["Vector"]


def _by_id(sockets, identifier):
    """ShaderNodeMix has several sockets per name (one per data type): pick by identifier."""
    return next(s for s in sockets if s.identifier == identifier)


def build_shading_group(bpy):
    """The node group (re)built in bpy.data.node_groups; an existing group of that name is rebuilt in place."""
    tree = bpy.data.node_groups.get(GROUP_NAME)
    if tree is None:
        tree = bpy.data.node_groups.new(GROUP_NAME, "CompositorNodeTree")
    tree.nodes.clear()
    tree.interface.clear()
    for name, typ, default in PASSES + PARAMETERS:
        s = tree.interface.new_socket(name=name, in_out="INPUT", socket_type=typ)
        s.default_value = default
    tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    tree.interface.new_socket(name="Alpha", in_out="OUTPUT", socket_type="NodeSocketFloat")
    tree.interface.new_socket(name="Depth", in_out="OUTPUT", socket_type="NodeSocketFloat")
    b = _Builder(tree)
    gi = b.node("NodeGroupInput")
    go = tree.nodes.new("NodeGroupOutput")
    i = gi.outputs
    n = i["View Normal"]
    l = b.vmath("NORMALIZE", i["Light Direction"])
    ndl = b.vmath("DOT_PRODUCT", n, l)
    lambert = b.math("MULTIPLY_ADD", b.math("ABSOLUTE", ndl), i["Diffuse"], i["Ambient"])
    base = b.vmath("SCALE", i["Color"], scale=lambert)
    # specular: n turned towards the viewer (+z), r = 2 (f.l) f - l, highlight max(r_z, 0)^shininess when f.l > 0
    sep_n = b.node("ShaderNodeSeparateXYZ")
    b.link(n, sep_n.inputs[0])
    flip = b.math("MULTIPLY_ADD", b.math("LESS_THAN", sep_n.outputs["Z"], 0.0), -2.0, 1.0)  # -1 if n_z < 0
    facing = b.vmath("SCALE", n, scale=flip)
    fdl = b.vmath("DOT_PRODUCT", facing, l)
    sep_l = b.node("ShaderNodeSeparateXYZ")
    b.link(l, sep_l.inputs[0])
    f_z = b.math("MULTIPLY", sep_n.outputs["Z"], flip)
    r_z = b.math("SUBTRACT", b.math("MULTIPLY", b.math("MULTIPLY", fdl, f_z), 2.0), sep_l.outputs["Z"])
    lit = b.math("POWER", b.math("MAXIMUM", b.math("MINIMUM", r_z, 1.0), 0.0), i["Shininess"])
    lit = b.math("MULTIPLY", lit, b.math("GREATER_THAN", fdl, 0.0))
    spec = b.math("MULTIPLY", lit, i["Specular"])
    comb = b.node("ShaderNodeCombineXYZ")
    for k in "XYZ":
        b.link(spec, comb.inputs[k])
    rgb = b.vmath("ADD", base, comb.outputs[0])
    ao_factor = b.math("ADD", b.math("MULTIPLY", i["AO Strength"], i["AO"]), b.math("SUBTRACT", 1.0, i["AO Strength"]))
    rgb = b.vmath("SCALE", rgb, scale=ao_factor)
    alpha = b.math("MAXIMUM", b.math("MINIMUM", i["Alpha"], 1.0), 0.0)
    mix = b.node("ShaderNodeMix", data_type="RGBA", blend_type="MIX", clamp_factor=True)
    b.link(alpha, _by_id(mix.inputs, "Factor_Float"))
    b.link(i["Background"], _by_id(mix.inputs, "A_Color"))
    b.link(rgb, _by_id(mix.inputs, "B_Color"))
    go.location = (b.x, 0)
    b.link(_by_id(mix.outputs, "Result_Color"), go.inputs["Image"])
    b.link(alpha, go.inputs["Alpha"])
    b.link(i["Depth"], go.inputs["Depth"])
    return tree
