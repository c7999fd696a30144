"""moderngl renderer on a headless EGL context (Mesa's llvmpipe renders it on the CPU).

One geometry pass writes colour, camera-frame normals + metric depth, and instance ids into three
attachments at once. Transparent items need the colour of what lies behind them, so when any item
is transparent an extra pass first renders the opaque items alone into a background texture.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from activepose.errors import InputError

from .projection import gl_projection_from_K
from .types import Light, RenderItem, RenderOutput

__all__ = ["GLRenderer", "RendererUnavailable"]

log = logging.getLogger(__name__)

MAX_LIGHTS = 4
"""Most lights one :meth:`GLRenderer.render` call shades with (the shader's array size)."""


class RendererUnavailable(RuntimeError):
    """The requested backend cannot start on this machine (no EGL, missing package, ...)."""


_VERT = """
#version 330
uniform mat4 u_P;
uniform mat4 u_T_c_o;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_pos_c;
out vec3 v_normal_c;
out vec3 v_pos_o;
void main() {
    vec4 p = u_T_c_o * vec4(in_pos, 1.0);
    v_pos_c = p.xyz;
    v_normal_c = mat3(u_T_c_o) * in_normal;
    v_pos_o = in_pos;
    gl_Position = u_P * p;
}
"""

_FRAG = """
#version 330
#define MAX_LIGHTS 4
uniform vec3 u_albedo;
uniform float u_specular;
uniform float u_shininess;
uniform float u_metallic;
uniform float u_transparency;
uniform float u_refraction;
uniform float u_noise;
uniform float u_noise_scale;
uniform vec3 u_light_pos;
uniform float u_light_intensity;
uniform float u_ambient;
uniform int u_n_lights;  // 0: the one white light above; else the tinted lights below
uniform vec3 u_lights_pos[MAX_LIGHTS];
uniform vec3 u_lights_rgb[MAX_LIGHTS];
uniform int u_instance;
uniform int u_use_bg;
uniform vec2 u_viewport;
uniform sampler2D u_bg;
in vec3 v_pos_c;
in vec3 v_normal_c;
in vec3 v_pos_o;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec4 f_geom;
layout(location = 2) out int f_instance;

float hash(vec3 p) {
    p = fract(p * 0.3183099 + vec3(0.1, 0.2, 0.3));
    p *= 17.0;
    return fract(p.x * p.y * p.z * (p.x + p.y + p.z));
}
float value_noise(vec3 x) {
    vec3 i = floor(x);
    vec3 f = fract(x);
    f = f * f * (3.0 - 2.0 * f);
    return mix(mix(mix(hash(i + vec3(0, 0, 0)), hash(i + vec3(1, 0, 0)), f.x),
                   mix(hash(i + vec3(0, 1, 0)), hash(i + vec3(1, 1, 0)), f.x), f.y),
               mix(mix(hash(i + vec3(0, 0, 1)), hash(i + vec3(1, 0, 1)), f.x),
                   mix(hash(i + vec3(0, 1, 1)), hash(i + vec3(1, 1, 1)), f.x), f.y), f.z);
}
// A crude studio environment: bright top, dark floor, a few hard bands so that shiny metal
// reflects sharp structure (the false edges that hurt edge-based matching on real parts).
vec3 environment(vec3 r) {
    float t = r.y * -1.0;
    vec3 env = mix(vec3(0.08), vec3(0.9), smoothstep(-0.2, 0.6, t));
    env += 0.6 * step(0.93, sin(9.0 * r.x + 3.0 * r.z)) ;
    return env;
}
void main() {
    vec3 n = normalize(v_normal_c);
    vec3 v = normalize(-v_pos_c);
    if (dot(n, v) < 0.0) n = -n;  // two-sided lighting: meshes need not be consistently wound
    vec3 l = normalize(u_light_pos - v_pos_c);
    vec3 h = normalize(l + v);
    float ndl = max(dot(n, l), 0.0);
    float spec = pow(max(dot(n, h), 0.0), u_shininess) * step(0.0, ndl);
    vec3 albedo = u_albedo;
    if (u_noise > 0.0) {
        float nz = value_noise(v_pos_o / u_noise_scale) * 0.65 + value_noise(v_pos_o / (0.23 * u_noise_scale)) * 0.35;
        albedo *= (1.0 - u_noise) + 2.0 * u_noise * nz;
    }
    vec3 spec_col = mix(vec3(1.0), albedo, u_metallic);
    vec3 r = reflect(-v, n);
    vec3 diffuse = albedo * (1.0 - 0.8 * u_metallic);
    vec3 color;
    vec3 glare;
    if (u_n_lights == 0) {
        color = diffuse * (u_ambient + u_light_intensity * ndl)
              + u_light_intensity * u_specular * spec * spec_col
              + u_metallic * u_specular * 0.5 * environment(r) * spec_col;
        glare = vec3(u_light_intensity * max(u_specular, 0.5) * spec);
    } else {
        // A separate branch so that one white light keeps exactly the images it always gave.
        vec3 lit = vec3(u_ambient);
        vec3 highlight = vec3(0.0);
        for (int i = 0; i < u_n_lights; ++i) {
            vec3 li = normalize(u_lights_pos[i] - v_pos_c);
            float nd = max(dot(n, li), 0.0);
            float sp = pow(max(dot(n, normalize(li + v)), 0.0), u_shininess) * step(0.0, nd);
            lit += u_lights_rgb[i] * nd;
            highlight += u_lights_rgb[i] * sp;
        }
        color = diffuse * lit + u_specular * highlight * spec_col
              + u_metallic * u_specular * 0.5 * environment(r) * spec_col;
        glare = max(u_specular, 0.5) * highlight;
    }
    if (u_transparency > 0.0 && u_use_bg == 1) {
        float cos_t = clamp(dot(n, v), 0.0, 1.0);
        float fresnel = 0.04 + 0.96 * pow(1.0 - cos_t, 5.0);
        vec2 uv = gl_FragCoord.xy / u_viewport + n.xy * vec2(1.0, -1.0) * u_refraction / u_viewport.x;
        vec3 behind = texture(u_bg, clamp(uv, vec2(0.0), vec2(1.0))).rgb * mix(vec3(1.0), albedo, 0.3);
        // Light crossing a thick part at a grazing angle is bent away and absorbed: transparent
        // parts show dark rims around a clear centre, the cue that makes them visible at all.
        float rim = mix(0.2, 1.0, pow(cos_t, 0.7));
        vec3 glass = (1.0 - fresnel) * behind * rim + fresnel * environment(r) + glare;
        color = mix(color, glass, u_transparency);
    }
    f_color = vec4(pow(clamp(color, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    f_geom = vec4(n, v_pos_c.z);
    f_instance = u_instance;
}
"""

_MASK_FRAG = """
#version 330
out float f_mask;
void main() { f_mask = 1.0; }
"""


class GLRenderer:
    """Headless OpenGL renderer. Register meshes once with :meth:`add_mesh`, then :meth:`render`.

    Args:
        width, height: image size in pixels.
        near, far: clip planes in metres.
    """

    backend = "gl"

    def __init__(self, width: int = 640, height: int = 480, near: float = 0.02, far: float = 5.0):
        try:
            import moderngl
        except ImportError as e:  # pragma: no cover - dependency is declared
            raise RendererUnavailable(f"moderngl is not installed: {e}") from e
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:
            raise RendererUnavailable(
                f"cannot create a headless EGL OpenGL context ({e}); install Mesa's EGL "
                "(Debian: libegl1 libgl1-mesa-dri) or use backend='tiny'"
            ) from e
        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self._prog = self.ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
        self._mask_prog = self.ctx.program(vertex_shader=_VERT, fragment_shader=_MASK_FRAG)
        self._meshes: dict[str, tuple] = {}
        size = (self.width, self.height)
        self._color = self.ctx.texture(size, 4, dtype="f1")
        self._geom = self.ctx.texture(size, 4, dtype="f4")
        self._inst = self.ctx.texture(size, 1, dtype="i4")
        self._depth = self.ctx.depth_renderbuffer(size)
        self._fbo = self.ctx.framebuffer([self._color, self._geom, self._inst], self._depth)
        self._bg = self.ctx.texture(size, 4, dtype="f1")
        self._bg.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self._bg_geom = self.ctx.texture(size, 4, dtype="f4")
        self._bg_inst = self.ctx.texture(size, 1, dtype="i4")
        self._bg_fbo = self.ctx.framebuffer([self._bg, self._bg_geom, self._bg_inst], self._depth)
        # Clearing a framebuffer writes the clear colour's bits into integer attachments too, so the
        # background colour is cleared through framebuffers that hold the colour texture alone.
        self._color_only = self.ctx.framebuffer([self._color])
        self._bg_only = self.ctx.framebuffer([self._bg])
        self._mask_tex = self.ctx.texture(size, 1, dtype="f1")
        self._mask_fbo = self.ctx.framebuffer([self._mask_tex], self._depth)

    # -- meshes -----------------------------------------------------------------------------
    def add_mesh(self, key: str, mesh, smooth_angle_deg: float = 30.0) -> None:
        """Upload ``mesh`` (trimesh, metres) under ``key``; sharp edges stay sharp in the shading."""
        if key in self._meshes:
            return
        with self.ctx:  # each renderer makes its own context current (several may live in one process)
            self._add_mesh(key, mesh, smooth_angle_deg)

    def _add_mesh(self, key: str, mesh, smooth_angle_deg: float) -> None:
        import trimesh

        shaded = trimesh.graph.smooth_shade(mesh, angle=np.radians(smooth_angle_deg))
        data = np.hstack([shaded.vertices, shaded.vertex_normals]).astype("f4")
        vbo = self.ctx.buffer(data.tobytes())
        ibo = self.ctx.buffer(np.asarray(shaded.faces, dtype="i4").tobytes())
        vao = self.ctx.vertex_array(self._prog, [(vbo, "3f 3f", "in_pos", "in_normal")], ibo)
        vao_mask = self.ctx.vertex_array(self._mask_prog, [(vbo, "3f 12x", "in_pos")], ibo)
        lo, hi = shaded.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self._meshes[key] = (vao, vao_mask, vbo, ibo, corners)

    def has_mesh(self, key: str) -> bool:
        return key in self._meshes

    # -- rendering --------------------------------------------------------------------------
    def _setup(self, K: np.ndarray) -> None:
        import moderngl

        P = gl_projection_from_K(np.asarray(K, float), self.width, self.height, self.near, self.far)
        for prog in (self._prog, self._mask_prog):
            prog["u_P"].write(P.T.astype("f4").tobytes())
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)

    def _draw(self, items: Sequence[RenderItem], lights: Sequence[Light], use_bg: bool) -> None:
        prog = self._prog
        light = lights[0]
        prog["u_light_pos"].value = tuple(float(x) for x in light.position_c)
        prog["u_light_intensity"].value = float(light.intensity)
        tinted = len(lights) > 1 or tuple(light.color) != (1.0, 1.0, 1.0)
        prog["u_n_lights"].value = len(lights) if tinted else 0
        prog["u_ambient"].value = float(sum(lt.ambient for lt in lights)) if tinted else float(light.ambient)
        if tinted:
            pos = np.zeros((MAX_LIGHTS, 3), "f4")
            rgb = np.zeros((MAX_LIGHTS, 3), "f4")
            for i, lt in enumerate(lights):
                pos[i] = lt.position_c
                rgb[i] = np.asarray(lt.color, float) * lt.intensity
            prog["u_lights_pos"].write(pos.tobytes())
            prog["u_lights_rgb"].write(rgb.tobytes())
        prog["u_viewport"].value = (float(self.width), float(self.height))
        prog["u_use_bg"].value = int(use_bg)
        if use_bg:
            self._bg.use(location=0)
            prog["u_bg"].value = 0
        for it in items:
            m = it.material
            prog["u_T_c_o"].write(np.asarray(it.T_c_o, dtype="f4").T.tobytes())
            prog["u_albedo"].value = tuple(float(x) for x in m.albedo)
            prog["u_specular"].value = float(m.specular)
            prog["u_shininess"].value = float(m.shininess)
            prog["u_metallic"].value = float(m.metallic)
            prog["u_transparency"].value = float(m.transparency)
            prog["u_refraction"].value = float(m.refraction_px) * self.width / 640.0
            prog["u_noise"].value = float(m.noise)
            prog["u_noise_scale"].value = float(m.noise_scale_m)
            prog["u_instance"].value = int(it.instance_id)
            self._meshes[it.mesh_key][0].render()

    def render(self, K: np.ndarray, items: Sequence[RenderItem], light: Light | Sequence[Light] | None = None,
               background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> RenderOutput:
        """Render ``items`` seen through ``K`` (3, 3); returns RGB, depth, instance ids and normals.

        ``light``: one light or up to :data:`MAX_LIGHTS` (their ambient terms add up); None: ``Light()``.
        """
        # Without making our context current, a renderer created earlier in the same process would
        # draw into (and read back from) the most recently created one.
        with self.ctx:
            return self._render(K, items, light, background)

    def _render(self, K, items, light, background) -> RenderOutput:
        lights = [Light()] if light is None else [light] if isinstance(light, Light) else list(light)
        if not 1 <= len(lights) <= MAX_LIGHTS:
            raise InputError(f"render() takes 1 to {MAX_LIGHTS} lights, got {len(lights)}")
        self._check_items(items)
        self._setup(K)
        if any(it.material.transparency > 0 for it in items):
            self._clear(self._bg_fbo, self._bg_only, background)
            self._draw([it for it in items if it.material.transparency == 0], lights, use_bg=False)
        self._clear(self._fbo, self._color_only, background)
        self._draw(items, lights, use_bg=True)
        H, W = self.height, self.width
        rgb = np.frombuffer(self._fbo.read(components=3, attachment=0), np.uint8).reshape(H, W, 3)
        geom = np.frombuffer(self._fbo.read(components=4, attachment=1, dtype="f4"), np.float32)
        geom = geom.reshape(H, W, 4)
        inst = np.frombuffer(self._fbo.read(components=1, attachment=2, dtype="i4"), np.int32)
        inst = inst.reshape(H, W)
        # GL rows start at the bottom; OpenCV rows at the top.
        rgb, geom, inst = rgb[::-1], geom[::-1], inst[::-1]
        return RenderOutput(
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(geom[..., 3]),
            instance=np.ascontiguousarray(inst),
            normals=np.ascontiguousarray(geom[..., :3]),
        )

    @staticmethod
    def _clear(fbo, color_only, background) -> None:
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        color_only.clear(*background, 1.0)
        fbo.use()

    def render_masks(self, K: np.ndarray, items: Sequence[RenderItem]) -> np.ndarray:
        """Unoccluded silhouette of each item rendered alone: (N, H, W) bool (BOP ``mask/``)."""
        with self.ctx:
            return self._render_masks(K, items)

    def _render_masks(self, K: np.ndarray, items: Sequence[RenderItem]) -> np.ndarray:
        self._check_items(items)
        self._setup(K)
        self._mask_fbo.use()
        H, W = self.height, self.width
        out = np.zeros((len(items), H, W), dtype=bool)
        for i, it in enumerate(items):
            box = self._screen_box(K, it)
            if box is None:
                continue
            x0, y0, x1, y1 = box
            self._mask_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            self._mask_prog["u_T_c_o"].write(np.asarray(it.T_c_o, dtype="f4").T.tobytes())
            self._meshes[it.mesh_key][1].render()
            # Reading back only the item's screen box: full-frame reads dominate otherwise.
            buf = self._mask_fbo.read(viewport=(x0, H - y1, x1 - x0, y1 - y0), components=1, attachment=0)
            out[i, y0:y1, x0:x1] = np.frombuffer(buf, np.uint8).reshape(y1 - y0, x1 - x0)[::-1] > 0
        return out

    def _screen_box(self, K: np.ndarray, it: RenderItem) -> tuple[int, int, int, int] | None:
        """Pixel box [x0, x1) × [y0, y1) (OpenCV rows) that holds the item, None if off-screen."""
        corners = self._meshes[it.mesh_key][4]
        p = corners @ np.asarray(it.T_c_o)[:3, :3].T + np.asarray(it.T_c_o)[:3, 3]
        if (p[:, 2] <= self.near).any():
            return 0, 0, self.width, self.height  # straddles the camera plane: read it all
        uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.width), min(y1, self.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return int(x0), int(y0), int(x1), int(y1)

    def _check_items(self, items: Sequence[RenderItem]) -> None:
        for it in items:
            if it.mesh_key not in self._meshes:
                raise KeyError(f"mesh {it.mesh_key!r} was not registered with add_mesh()")
            if it.instance_id <= 0:
                raise InputError(f"instance ids must be > 0 (0 is background), got {it.instance_id}")

    def release(self) -> None:
        self.ctx.release()
