"""The OpenGL renderer: ``moderngl`` with a standalone EGL context, one draw pass into colour,
NOCS and camera-z attachments (:mod:`glissando.synth.render`).
"""

from __future__ import annotations

import numpy as np

from glissando.synth.scene import (
    Material,
    Renderer,
    RenderOutput,
    SceneSpec,
    camera_vertices,
    check_scene,
    plane_vertices,
)

# --------------------------------------------------------------------------------------------
# OpenGL (moderngl + EGL)

_VERTEX_SHADER = """
#version 400
uniform vec4 intr;      // fx, fy, cx, cy
uniform vec4 vp;        // width, height, near, far
in vec3 in_cam;         // camera-space position (metres), transformed on the CPU
in vec3 in_can;         // canonical (NOCS) coordinate, or plane-local metres for the plane
in vec3 in_normal;      // camera-space normal
out vec3 g_can;
out vec3 g_cam;
out vec3 g_normal;
void main() {
    vec3 cam = in_cam;
    g_can = in_can;
    g_cam = cam;
    g_normal = in_normal;
    float W = vp.x, H = vp.y, n = vp.z, f = vp.w;
    // OpenCV pixel u = fx X/Z + cx samples at window x = u + 0.5; image row v at window y = v + 0.5
    gl_Position = vec4(
        (2.0 * intr.x / W) * cam.x + (2.0 * (intr.z + 0.5) / W - 1.0) * cam.z,
        (2.0 * intr.y / H) * cam.y + (2.0 * (intr.w + 0.5) / H - 1.0) * cam.z,
        ((f + n) * cam.z - 2.0 * f * n) / (f - n),
        cam.z);
}
"""

# The geometry shader hands each fragment its whole triangle (camera-space and canonical corners),
# so that the fragment shader intersects the pixel-centre ray with the triangle in double
# precision, exactly as EmbreeRenderer re-intersects its hit triangle, instead of relying on the
# rasteriser's float attribute interpolation (llvmpipe's is good to ~1e-5 only). The result is
# the same perspective-correct interpolation of camera z and canonical coordinates, computed
# accurately, so the two renderers agree to ~1e-7 wherever they hit the same triangle.
_GEOMETRY_SHADER = """
#version 400
layout(triangles) in;
layout(triangle_strip, max_vertices = 3) out;
in vec3 g_can[];
in vec3 g_cam[];
in vec3 g_normal[];
flat out vec3 p0;
flat out vec3 p1;
flat out vec3 p2;
flat out vec3 c0;
flat out vec3 c1;
flat out vec3 c2;
flat out float tri_id;
out vec3 v_normal;
out vec3 v_pat;
out vec3 v_cam;
void main() {
    for (int i = 0; i < 3; ++i) {
        tri_id = float(gl_PrimitiveIDIn);
        p0 = g_cam[0]; p1 = g_cam[1]; p2 = g_cam[2];
        c0 = g_can[0]; c1 = g_can[1]; c2 = g_can[2];
        v_normal = g_normal[i];
        v_pat = g_can[i];
        v_cam = g_cam[i];
        gl_Position = gl_in[i].gl_Position;
        EmitVertex();
    }
    EndPrimitive();
}
"""

_FRAGMENT_SHADER = """
#version 400
uniform vec4 intr;        // fx, fy, cx, cy
uniform vec3 color_a;
uniform vec3 color_b;
uniform int pattern;
uniform float frequency;
uniform vec3 phase;
uniform float specular;
uniform float shininess;
uniform vec3 light_dir;
uniform vec3 light_color;
uniform float light_intensity;
uniform float ambient;
uniform float exposure;
uniform float inst_id;    // 0 for the plane
uniform float is_object;  // 1 for objects: write NOCS and depth
flat in vec3 p0;
flat in vec3 p1;
flat in vec3 p2;
flat in vec3 c0;
flat in vec3 c1;
flat in vec3 c2;
flat in float tri_id;
in vec3 v_normal;
in vec3 v_pat;
in vec3 v_cam;
layout(location = 0) out vec4 out_color;  // RGBA8: rgb, instance id / 255 in alpha
layout(location = 1) out vec4 out_nocs;   // RGBA32F: canonical xyz, triangle index in alpha
layout(location = 2) out float out_depth; // R32F: camera z

float pattern_value(vec3 p) {
    if (pattern == 1) return 0.5 + 0.5 * sin(6.2831853 * frequency * p.y + phase.x);
    if (pattern == 2) {
        float c = dot(floor(frequency * p + phase), vec3(1.0));
        return c - 2.0 * floor(c * 0.5);
    }
    if (pattern == 3) {
        float w = sin(frequency * (p.x + 0.5 * sin(1.3 * frequency * p.y + phase.y)) + phase.x);
        return 0.5 + 0.5 * w * cos(frequency * p.z + phase.z);
    }
    if (pattern == 4) return abs(p.y - 0.3 * phase.x) < 0.12 + 0.08 * phase.y ? 1.0 : 0.0;
    return 0.0;
}

void main() {
    vec3 can;
    vec3 cam;
    double z = 0.0LF;
    if (is_object > 0.5) {
        // Pixel-centre ray through (u, v) = window coordinate - 0.5 (rows are not flipped).
        dvec2 uv = dvec2(gl_FragCoord.xy) - 0.5LF;
        dvec3 d = dvec3((uv.x - double(intr.z)) / double(intr.x),
                        (uv.y - double(intr.w)) / double(intr.y), 1.0LF);
        // Moller-Trumbore with the ray origin at the camera centre (twin: _intersect_numpy).
        dvec3 q0 = dvec3(p0);
        dvec3 e1 = dvec3(p1) - q0;
        dvec3 e2 = dvec3(p2) - q0;
        dvec3 pv = cross(d, e2);
        double inv_det = 1.0LF / dot(e1, pv);
        dvec3 tv = -q0;
        double b1 = dot(tv, pv) * inv_det;
        dvec3 qv = cross(tv, e1);
        double b2 = dot(d, qv) * inv_det;
        z = dot(e2, qv) * inv_det;   // ray parameter = camera z because d.z = 1
        can = vec3((1.0LF - b1 - b2) * dvec3(c0) + b1 * dvec3(c1) + b2 * dvec3(c2));
        cam = vec3(z * d);
    } else {
        // The support plane: no NOCS or depth written, float interpolation is plenty for colour.
        can = v_pat;
        cam = v_cam;
    }

    float tw = pattern_value(can);
    vec3 albedo = mix(color_a, color_b, tw);
    vec3 n = normalize(v_normal);
    vec3 v = normalize(-cam);
    if (dot(n, v) < 0.0) n = -n;
    vec3 l = normalize(light_dir);
    float diffuse = max(dot(n, l), 0.0);
    vec3 h = normalize(v + l);
    float spec = specular * pow(max(dot(n, h), 0.0), shininess);
    vec3 rgb = exposure * (albedo * (ambient + light_intensity * diffuse) + spec) * light_color;
    // unorm8 stores round(255 a): an integer id k written as k / 255 reads back exactly.
    out_color = vec4(clamp(rgb, 0.0, 1.0), inst_id / 255.0);
    out_nocs = vec4(can * is_object, is_object > 0.5 ? tri_id : -1.0);
    out_depth = float(z) * is_object;
}
"""

_BG_VERTEX_SHADER = """
#version 400
in vec2 in_xy;
out float v_row;
uniform float height;
void main() {
    // NDC y = 2 (v + 0.5) / H - 1 (image row v, see the main vertex shader); quad spans all.
    v_row = ((in_xy.y + 1.0) * 0.5 * height - 0.5) / max(height - 1.0, 1.0);
    gl_Position = vec4(in_xy, 0.0, 1.0);
}
"""

_BG_FRAGMENT_SHADER = """
#version 400
uniform vec3 top;
uniform vec3 bottom;
in float v_row;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec4 out_nocs;
layout(location = 2) out float out_depth;
void main() {
    out_color = vec4(mix(top, bottom, v_row), 0.0);
    out_nocs = vec4(0.0, 0.0, 0.0, -1.0);
    out_depth = 0.0;
}
"""


def egl_available() -> bool:
    """Whether a headless EGL OpenGL 3.3 context can be created here."""
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        ctx.release()
        return True
    except Exception:
        return False


class GLRenderer(Renderer):
    """moderngl + EGL rasteriser: one pass into colour+id (RGBA8), NOCS (float32) and depth
    (float32) targets, no MSAA.

    Camera-space vertices are computed on the CPU (float64, rounded to float32: the very arrays the
    embree renderer traces), uploaded per frame; meshes are small, so this costs little.
    """

    name = "gl"

    def __init__(self) -> None:
        import moderngl

        self.ctx = moderngl.create_standalone_context(backend="egl", require=400)
        self.prog = self.ctx.program(
            vertex_shader=_VERTEX_SHADER,
            geometry_shader=_GEOMETRY_SHADER,
            fragment_shader=_FRAGMENT_SHADER,
        )
        self.bg_prog = self.ctx.program(
            vertex_shader=_BG_VERTEX_SHADER, fragment_shader=_BG_FRAGMENT_SHADER
        )
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32)
        self._bg_vbo = self.ctx.buffer(quad.tobytes())
        self._bg_vao = self.ctx.vertex_array(self.bg_prog, [(self._bg_vbo, "2f", "in_xy")])
        self._fbo = None
        self._fbo_size = None
        self._textures: list = []

    def _framebuffer(self, width: int, height: int):
        if self._fbo_size != (width, height):
            if self._fbo is not None:
                self._fbo.release()
                for tex in self._textures:
                    tex.release()
                self._depth_rb.release()
            size = (width, height)
            # Three targets (fewer, narrower targets render measurably faster on llvmpipe).
            self._textures = [
                self.ctx.texture(size, 4, dtype="f1"),  # colour RGB 8-bit, A = instance id
                self.ctx.texture(size, 4, dtype="f4"),  # NOCS xyz, A = triangle index (-1: none)
                self.ctx.texture(size, 1, dtype="f4"),  # camera z, metres
            ]
            self._depth_rb = self.ctx.depth_renderbuffer(size)
            self._fbo = self.ctx.framebuffer(self._textures, self._depth_rb)
            self._fbo_size = size
        return self._fbo

    def _set_material(self, mat: Material) -> None:
        prog = self.prog
        prog["color_a"].value = tuple(float(c) for c in mat.color_a)
        prog["color_b"].value = tuple(float(c) for c in mat.color_b)
        prog["pattern"].value = int(mat.pattern)
        prog["frequency"].value = float(mat.frequency)
        prog["phase"].value = tuple(float(c) for c in mat.phase)
        prog["specular"].value = float(mat.specular)
        prog["shininess"].value = float(mat.shininess)

    def _draw(self, cam, attr, normals, faces, mat: Material, inst_id: int, is_object: bool):
        import moderngl

        data = np.concatenate([cam, attr, normals], axis=1).astype(np.float32)
        vbo = self.ctx.buffer(np.ascontiguousarray(data).tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(faces, dtype=np.int32).tobytes())
        vao = self.ctx.vertex_array(
            self.prog,
            [(vbo, "3f 3f 3f", "in_cam", "in_can", "in_normal")],
            index_buffer=ibo,
            index_element_size=4,
        )
        self._set_material(mat)
        self.prog["inst_id"].value = float(inst_id)
        self.prog["is_object"].value = 1.0 if is_object else 0.0
        vao.render(moderngl.TRIANGLES)
        vao.release()
        vbo.release()
        ibo.release()

    def render(self, scene: SceneSpec) -> RenderOutput:
        import moderngl

        check_scene(scene)
        W, H = scene.width, scene.height
        fbo = self._framebuffer(W, H)
        fbo.use()
        self.ctx.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        # Background gradient first, without depth, then the scene with the depth test.
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.bg_prog["top"].value = tuple(float(c) for c in scene.background_top)
        self.bg_prog["bottom"].value = tuple(float(c) for c in scene.background_bottom)
        self.bg_prog["height"].value = float(H)
        self._bg_vao.render(moderngl.TRIANGLE_STRIP)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.depth_func = "<"

        K = np.asarray(scene.K, np.float64)
        prog = self.prog
        prog["intr"].value = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        prog["vp"].value = (float(W), float(H), float(scene.near), float(scene.far))
        light = np.asarray(scene.light_dir, np.float64)
        prog["light_dir"].value = tuple(light / np.linalg.norm(light))
        prog["light_color"].value = tuple(float(c) for c in scene.light_color)
        prog["light_intensity"].value = float(scene.light_intensity)
        prog["ambient"].value = float(scene.ambient)
        prog["exposure"].value = float(scene.exposure)

        if scene.plane is not None:
            cam, local, nrm, faces = plane_vertices(scene.plane)
            self._draw(cam, local, nrm, faces, scene.plane.material, 0, False)
        for obj in scene.objects:
            cam, nrm = camera_vertices(obj)
            self._draw(
                cam, obj.mesh.positions, nrm, obj.mesh.faces, obj.material, obj.inst_id, True
            )

        tex_color, tex_nocs, tex_depth = self._textures
        rgba = np.frombuffer(tex_color.read(), np.uint8).reshape(H, W, 4)
        nocs4 = np.frombuffer(tex_nocs.read(), np.float32).reshape(H, W, 4)
        depth = np.frombuffer(tex_depth.read(), np.float32).reshape(H, W)
        # Views into the read buffers (no copies): the encoders accept strided arrays.
        return RenderOutput(
            rgba[..., :3],
            nocs4[..., :3],
            depth,
            rgba[..., 3].astype(np.int32),
            np.rint(nocs4[..., 3]).astype(np.int32),
        )

    def close(self) -> None:
        self.ctx.release()
