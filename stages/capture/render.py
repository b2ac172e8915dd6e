"""OpenGL rendering of the synthetic studio (moderngl on EGL; Mesa llvmpipe where there is no GPU).

A frame is rendered through an ideal pinhole at `supersample` times the resolution over a virtual
image wide enough to hold the whole distorted field of view, area-downsampled, then remapped through
the camera's OpenCV distortion (the map is computed once per camera), and finally passed through the
sensor: colour gains, a slight blur and Gaussian noise. Lighting: ambient, two diffuse lights and a
Blinn-Phong specular term.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from calibration.camera import Camera
from stages.mesh_geometry import vertex_normals

VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec2 v_uv;
void main() {
    v_pos = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330
uniform sampler2D albedo;
uniform vec3 eye;
uniform vec3 light_dir[2];
uniform float light_weight[2];
uniform float ambient;
uniform float specular;
uniform float shininess;
in vec3 v_pos;
in vec3 v_normal;
in vec2 v_uv;
out vec4 colour;
void main() {
    vec3 base = texture(albedo, v_uv).rgb;
    vec3 n = normalize(v_normal);
    vec3 view = normalize(eye - v_pos);
    if (dot(n, view) < 0.0) n = -n;
    float diffuse = ambient;
    float spec = 0.0;
    for (int i = 0; i < 2; i++) {
        vec3 l = normalize(light_dir[i]);
        diffuse += light_weight[i] * max(dot(n, l), 0.0);
        vec3 h = normalize(l + view);
        spec += light_weight[i] * pow(max(dot(n, h), 0.0), shininess);
    }
    colour = vec4(base * diffuse + specular * spec, 1.0);
}
"""


def one_blas_thread() -> threadpool_limits:
    """BLAS on one thread, for a process that poses meshes and renders them here: OpenBLAS's threads keep spinning
    after a product (posing's blend of the weights) and take the cores from llvmpipe's rasteriser threads (a
    preview frame of the demo: 19 ms of rendering with them, 12 ms without). The mesh products do not depend on
    the thread count. As a context manager it limits its block; called alone, the rest of the process."""
    return threadpool_limits(limits=1, user_api="blas")


def projection_from_K(K: np.ndarray, width: int, height: int, near: float = 0.05, far: float = 10.0) -> np.ndarray:
    """OpenGL clip matrix for OpenCV camera coordinates, pixel centres at integers (row-major)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([
        [2 * fx / width, 0, (2 * cx + 1) / width - 1, 0],
        [0, -2 * fy / height, 1 - (2 * cy + 1) / height, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0],
    ])


@dataclass
class Material:
    ambient: float = 0.38
    specular: float = 0.06
    shininess: float = 24.0


@dataclass
class DistortionView:
    """The virtual pinhole image a camera's distorted image is resampled from."""

    K_virtual: np.ndarray
    width: int
    height: int
    map_x: np.ndarray
    map_y: np.ndarray


def distortion_view(camera: Camera) -> DistortionView:
    """Where each pixel of the distorted image lies in an undistorted pinhole image of the same focal length."""
    w, h = camera.width, camera.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    norm = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, None, criteria).reshape(-1, 2)
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    px = norm[:, 0] * fx + cx
    py = norm[:, 1] * fy + cy
    pad_x = int(np.ceil(max(0.0, -px.min(), px.max() - (w - 1)))) + 2
    pad_y = int(np.ceil(max(0.0, -py.min(), py.max() - (h - 1)))) + 2
    K_virtual = camera.K.copy()
    K_virtual[0, 2] += pad_x
    K_virtual[1, 2] += pad_y
    map_x = (px + pad_x).reshape(h, w).astype(np.float32)
    map_y = (py + pad_y).reshape(h, w).astype(np.float32)
    return DistortionView(K_virtual, w + 2 * pad_x, h + 2 * pad_y, map_x, map_y)


def supersampled_K(K: np.ndarray, s: int) -> np.ndarray:
    """Intrinsics of the same view at s times the resolution (pixel centres stay at integers)."""
    out = K.copy()
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    return out


class Mesh:
    """A triangle mesh on the GPU: fixed faces and UVs, positions and normals updated per frame."""

    def __init__(self, renderer: Renderer, faces: np.ndarray, uvs: np.ndarray, texture_rgb: np.ndarray,
                 material: Material, n_vertices: int, anisotropy: float = 16.0, weld: np.ndarray | None = None):
        ctx = renderer.ctx
        self.faces, self.weld = faces, weld
        self.material = material
        self.vbo = ctx.buffer(reserve=n_vertices * 24)
        self.uv = ctx.buffer(uvs.astype("f4").tobytes())
        self.ibo = ctx.buffer(faces.astype("i4").tobytes())
        self.vao = ctx.vertex_array(renderer.program, [(self.vbo, "3f 3f", "in_pos", "in_normal"), (self.uv, "2f", "in_uv")],
                                    index_buffer=self.ibo)
        tex = np.ascontiguousarray(np.flipud(texture_rgb))
        self.texture = ctx.texture((tex.shape[1], tex.shape[0]), 3, tex.tobytes())
        self.texture.build_mipmaps()
        self.texture.anisotropy = anisotropy

    def set_texture(self, texture_rgb: np.ndarray) -> None:
        """Replace the texture (same size): the painted eyes change frame by frame."""
        self.texture.write(np.ascontiguousarray(np.flipud(texture_rgb)).tobytes())
        self.texture.build_mipmaps()

    def update(self, vertices: np.ndarray) -> None:
        normals = vertex_normals(vertices, self.faces, self.weld)
        self.vbo.write(np.hstack([vertices, normals]).astype("f4").tobytes())


class Renderer:
    def __init__(self, supersample: int = 2, light_dirs=((-0.5, 0.55, 1.0), (0.7, 0.1, 0.6)),
                 light_weights=(0.55, 0.25)):
        import moderngl

        self.ctx = moderngl.create_standalone_context(backend="egl")
        self.program = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self.program["light_dir"].value = [tuple(d) for d in light_dirs]
        self.program["light_weight"].value = tuple(light_weights)
        self.supersample = supersample
        self.views: dict[tuple, DistortionView] = {}  # by the intrinsics: a turntable's cameras share one view
        self.fbos: dict[tuple[int, int], object] = {}

    def mesh(self, faces: np.ndarray, uvs: np.ndarray, texture_rgb: np.ndarray, material: Material,
             n_vertices: int, anisotropy: float = 16.0, weld: np.ndarray | None = None) -> Mesh:
        """A mesh; `weld` (a mesh split at UV seams, stages/mesh_geometry.py) smooths its normals across the seams."""
        return Mesh(self, faces, uvs, texture_rgb, material, n_vertices, anisotropy, weld)

    def _fbo(self, w: int, h: int):
        if (w, h) not in self.fbos:
            self.fbos[(w, h)] = self.ctx.simple_framebuffer((w, h), components=3)
        return self.fbos[(w, h)]

    def render(self, camera: Camera, meshes: list[Mesh], background: tuple[float, float, float]) -> np.ndarray:
        """An ideal (noise-free) distorted image of the meshes, float RGB in [0, 1], shape (H, W, 3)."""
        import moderngl

        intrinsics = (camera.width, camera.height, camera.K.tobytes(), camera.dist.tobytes())
        if intrinsics not in self.views:
            self.views[intrinsics] = distortion_view(camera)
        view = self.views[intrinsics]
        s = self.supersample
        w, h = view.width * s, view.height * s
        fbo = self._fbo(w, h)
        fbo.use()
        fbo.clear(*background, 1.0)
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.ctx.front_face = "ccw"
        proj = projection_from_K(supersampled_K(view.K_virtual, s), w, h)
        mvp = proj @ camera.T_cam_world
        self.program["mvp"].write(mvp.T.astype("f4").tobytes())
        self.program["eye"].value = tuple(camera.centre)
        for mesh in meshes:
            self.program["ambient"].value = mesh.material.ambient
            self.program["specular"].value = mesh.material.specular
            self.program["shininess"].value = mesh.material.shininess
            mesh.texture.use(0)
            mesh.vao.render(moderngl.TRIANGLES)
        raw = np.frombuffer(fbo.read(components=3, alignment=1), dtype=np.uint8).reshape(h, w, 3)
        img = np.flipud(raw).astype(np.float32) / 255.0
        img = cv2.resize(img, (view.width, view.height), interpolation=cv2.INTER_AREA)
        return cv2.remap(img, view.map_x, view.map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def sensor(image: np.ndarray, camera: Camera, rng: np.random.Generator, noise_sigma: float, blur_sigma: float) -> np.ndarray:
    """Colour gains, lens/sensor blur and noise; returns uint8 RGB."""
    out = image * camera.gain.astype(np.float32)
    if blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma)
    if noise_sigma > 0:
        out = out + rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
    return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)
