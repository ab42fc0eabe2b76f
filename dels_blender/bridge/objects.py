"""numpy arrays -> Blender meshes, point objects, materials and images (foreach_set, no loops)."""
from __future__ import annotations

import numpy as np
import bpy

POINTS_GROUP = "DELS Mesh to Points"
POINT_MATERIAL = "DELS Point Color"
# the points' copy of `color` that the material reads (Cycles does not resolve an attribute
# called "color" on point clouds, so the node group stores it under this name too)
RENDER_COLOR = "dels_color"


def srgb_to_linear(rgb_u8: np.ndarray) -> np.ndarray:
    c = np.asarray(rgb_u8, dtype=np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _mesh_with_vertices(name: str, xyz: np.ndarray):
    xyz = np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1, 3)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(xyz))
    me.vertices.foreach_set("co", xyz.ravel())
    return me


def _add_point_attributes(me, rgb, confidence):
    n = len(me.vertices)
    if rgb is not None and n:
        rgba = np.ones((n, 4), np.float32)
        rgba[:, :3] = srgb_to_linear(np.asarray(rgb).reshape(-1, 3))
        attr = me.color_attributes.new("color", "FLOAT_COLOR", "POINT")
        attr.data.foreach_set("color", rgba.ravel())
        me.color_attributes.active_color = attr
        me.color_attributes.render_color_index = me.color_attributes.active_color_index
    if confidence is not None and n:
        attr = me.attributes.new("confidence", "FLOAT", "POINT")
        attr.data.foreach_set("value", np.ascontiguousarray(confidence, dtype=np.float32).ravel())


def point_material():
    """Emission of the `color` attribute: renders the photo colours as they are, without lights
    (the photos already carry the scene's lighting)."""
    mat = bpy.data.materials.get(POINT_MATERIAL)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(POINT_MATERIAL)
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = RENDER_COLOR
    emit = nt.nodes.new("ShaderNodeEmission")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    attr.location, emit.location, out.location = (-400, 0), (-150, 0), (100, 0)
    nt.links.new(attr.outputs["Color"], emit.inputs["Color"])
    emit.inputs["Strength"].default_value = 1.0
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    mat.diffuse_color = (0.8, 0.8, 0.8, 1.0)
    return mat


def points_node_group():
    ng = bpy.data.node_groups.get(POINTS_GROUP)
    if ng is not None:
        return ng
    ng = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    if hasattr(ng, "is_modifier"):
        ng.is_modifier = True
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = ng.interface.new_socket("Radius", in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value = 0.005
    radius.min_value = 0.0
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin = ng.nodes.new("NodeGroupInput")
    gout = ng.nodes.new("NodeGroupOutput")
    m2p = ng.nodes.new("GeometryNodeMeshToPoints")
    named = ng.nodes.new("GeometryNodeInputNamedAttribute")
    named.data_type = "FLOAT_COLOR"
    named.inputs["Name"].default_value = "color"
    store = ng.nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type = "FLOAT_COLOR"
    store.domain = "POINT"
    store.inputs["Name"].default_value = RENDER_COLOR
    setmat = ng.nodes.new("GeometryNodeSetMaterial")
    for node, x in ((gin, -600), (m2p, -350), (named, -350), (store, -100), (setmat, 150), (gout, 400)):
        node.location = (x, -250 if node is named else 0)
    value_in = next(i for i in store.inputs if i.name == "Value" and i.enabled)
    value_out = next(o for o in named.outputs if o.name == "Attribute" and o.enabled)
    ng.links.new(gin.outputs[0], m2p.inputs["Mesh"])
    ng.links.new(gin.outputs[1], m2p.inputs["Radius"])
    ng.links.new(m2p.outputs["Points"], store.inputs["Geometry"])
    ng.links.new(value_out, value_in)
    ng.links.new(store.outputs["Geometry"], setmat.inputs["Geometry"])
    ng.links.new(setmat.outputs["Geometry"], gout.inputs[0])
    setmat.inputs["Material"].default_value = point_material()
    return ng


def new_points_object(name: str, xyz, rgb=None, confidence=None, collection=None,
                      radius: float = 0.005):
    """A mesh of vertices with `color` / `confidence` attributes, shown as points through a
    Geometry Nodes "Mesh to Points" modifier with a material reading `color` (so it renders)."""
    me = _mesh_with_vertices(name, xyz)
    _add_point_attributes(me, rgb, confidence)
    me.materials.append(point_material())
    me.update()
    obj = bpy.data.objects.new(name, me)
    mod = obj.modifiers.new("Points", "NODES")
    mod.node_group = points_node_group()
    sock = next(s for s in mod.node_group.interface.items_tree
                if getattr(s, "in_out", "") == "INPUT" and s.name == "Radius")
    mod[sock.identifier] = float(radius)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def new_mesh_object(name: str, vertices, faces, uv=None, image=None, collection=None):
    """A triangle mesh (vertices [V, 3], faces [F, 3]) with per-vertex UVs [V, 2] and, when
    `image` is given, a material that maps it through those UVs."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    faces = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
    me = _mesh_with_vertices(name, vertices)
    nf = len(faces)
    me.loops.add(3 * nf)
    me.loops.foreach_set("vertex_index", faces.ravel())
    me.polygons.add(nf)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    if uv is not None and nf:
        uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
        layer = me.uv_layers.new(name="Photo")
        layer.data.foreach_set("uv", np.ascontiguousarray(uv[faces.ravel()]).ravel())
    me.update(calc_edges=True)
    me.validate(verbose=False)
    if image is not None:
        me.materials.append(photo_material(image))
    obj = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def photo_material(image):
    mat = bpy.data.materials.new(f"DELS {image.name}")
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.extension = "EXTEND"
    tex.location = (-350, 200)
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 1.0
    return mat


def image_from_rgb(name: str, rgb: np.ndarray, pack: bool = True):
    """[H, W, 3] uint8 sRGB (row 0 = top) -> a packed Blender image (sRGB)."""
    rgb = np.asarray(rgb)
    H, W = rgb.shape[:2]
    img = bpy.data.images.new(name, W, H, alpha=False)
    img.use_fake_user = True     # kept in the .blend even when no material or camera uses it
    rgba = np.ones((H, W, 4), np.float32)
    rgba[..., :3] = rgb[..., :3].astype(np.float32) / 255.0
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())
    if pack:
        img.pack()
    return img


def image_from_data(name: str, data: np.ndarray, pack: bool = True):
    """[H, W] float data (row 0 = top) -> a float Blender image, colour space Non-Color, with the
    value in R, G and B (alpha 1), packed as OpenEXR so the values survive saving."""
    data = np.asarray(data, dtype=np.float32)
    H, W = data.shape
    img = bpy.data.images.new(name, W, H, alpha=False, float_buffer=True, is_data=True)
    img.use_fake_user = True
    # colour space first: changing it later reloads the image and drops the pixels set here
    img.colorspace_settings.is_data = True
    try:
        img.colorspace_settings.name = "Non-Color"
    except TypeError:
        pass
    if hasattr(img, "use_half_precision"):
        img.use_half_precision = False
    rgba = np.ones((H, W, 4), np.float32)
    rgba[..., :3] = data[::-1, :, None]
    img.pixels.foreach_set(rgba.ravel())
    if pack:
        img.file_format = "OPEN_EXR"
        img.pack()
    return img


def image_to_rgb(img) -> np.ndarray:
    """A Blender image -> [H, W, 3] uint8 (row 0 = top), colours as stored (no view transform)."""
    W, H = img.size
    px = np.empty(W * H * img.channels, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(H, W, img.channels)[::-1]
    if img.channels == 1:
        px = np.repeat(px, 3, axis=2)
    rgb = px[..., :3]
    if img.is_float:
        # float images hold linear values: back to sRGB bytes
        rgb = np.where(rgb <= 0.0031308, rgb * 12.92, 1.055 * np.power(np.clip(rgb, 0, None), 1 / 2.4) - 0.055)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def mesh_vertices(obj) -> np.ndarray:
    me = obj.data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)
