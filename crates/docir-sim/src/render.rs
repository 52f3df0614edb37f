//! A software rasterizer with a z-buffer: RGB `u8` (HWC) and segmentation ids `u16`.
//!
//! Pinhole cameras with square pixels, OpenCV axes (x right, y down, z forward in the camera
//! frame), pixel centres sampled at `(i + 0.5, j + 0.5)`. Triangles are clipped against the
//! near plane and a guard band around the image in camera space, snapped to 1/16 pixel and
//! filled with exact integer edge functions and the top-left rule, so triangles that share an
//! edge leave no gaps and never both cover a pixel. Depth is `1/z`, interpolated linearly in
//! screen space (perspective-correct). Shading is flat: ambient plus one Lambertian directional
//! light on the triangle normal. Back faces are culled on closed meshes only
//! ([`TriMesh::is_closed`]); open meshes are two-sided.
//!
//! [`Rasterizer`] owns its z-buffer and scratch space, so rendering does not allocate after the
//! first frame at a given size and mesh size.

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::mesh::TriMesh;

/// Errors of the renderer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    /// An output buffer does not match the camera's size.
    #[error(
        "{buffer} buffer has {got} elements, expected {expected} for a {width}×{height} camera"
    )]
    BufferSize {
        /// `"rgb"` or `"seg"`.
        buffer: &'static str,
        /// Elements given.
        got: usize,
        /// Elements expected (`width·height·3` for RGB, `width·height` for segmentation).
        expected: usize,
        /// Camera width.
        width: usize,
        /// Camera height.
        height: usize,
    },
    /// A camera parameter is out of range (names it).
    #[error("invalid camera: {0}")]
    InvalidCamera(&'static str),
    /// A lighting parameter is out of range (names it).
    #[error("invalid lighting: {0}")]
    InvalidLighting(&'static str),
}

/// A pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Vertical field of view in radians (the horizontal one follows from the aspect ratio).
    pub fov_y: f32,
    /// Near clipping distance (m, > 0). Geometry closer than this is cut away.
    pub near: f32,
    /// Far clipping distance (m).
    pub far: f32,
    /// World-from-camera pose; the camera looks along its +z axis, image x right, y down.
    pub pose: Isometry3<f32>,
}

impl PinholeCamera {
    /// Default near plane (m): small, as the wrist camera sits a few cm from objects.
    pub const DEFAULT_NEAR: f32 = 0.01;
    /// Default far plane (m).
    pub const DEFAULT_FAR: f32 = 10.0;

    /// A camera at `pose` with default near/far planes.
    ///
    /// # Errors
    /// [`RenderError::InvalidCamera`] (see [`PinholeCamera::validate`]).
    pub fn new(
        width: usize,
        height: usize,
        fov_y: f32,
        pose: Isometry3<f32>,
    ) -> Result<Self, RenderError> {
        let cam = PinholeCamera {
            width,
            height,
            fov_y,
            near: Self::DEFAULT_NEAR,
            far: Self::DEFAULT_FAR,
            pose,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// A camera at `eye` looking at `target`, with `up` giving the image's upward direction
    /// (image y points along −up projected on the image plane).
    ///
    /// # Errors
    /// [`RenderError::InvalidCamera`] if `eye == target`, `up` is parallel to the view direction,
    /// or any value is non-finite or out of range.
    pub fn look_at(
        eye: Point3<f32>,
        target: Point3<f32>,
        up: Vector3<f32>,
        fov_y: f32,
        width: usize,
        height: usize,
    ) -> Result<Self, RenderError> {
        let pose = look_at_pose(eye, target, up)?;
        Self::new(width, height, fov_y, pose)
    }

    /// Checks sizes, field of view, clipping planes and pose.
    ///
    /// # Errors
    /// [`RenderError::InvalidCamera`] naming the problem.
    pub fn validate(&self) -> Result<(), RenderError> {
        if self.width == 0 || self.height == 0 {
            return Err(RenderError::InvalidCamera(
                "width and height must be positive",
            ));
        }
        if self.width > 8192 || self.height > 8192 {
            return Err(RenderError::InvalidCamera(
                "width and height must be at most 8192",
            ));
        }
        if !(self.fov_y.is_finite() && self.fov_y > 1e-3 && self.fov_y < 3.1) {
            return Err(RenderError::InvalidCamera(
                "fov_y must be in (0.001, 3.1) radians",
            ));
        }
        if !(self.near.is_finite()
            && self.near > 0.0
            && self.far.is_finite()
            && self.far > self.near)
        {
            return Err(RenderError::InvalidCamera("need 0 < near < far, finite"));
        }
        let t = &self.pose.translation.vector;
        let r = &self.pose.rotation.coords;
        if !(t.iter().chain(r.iter()).all(|v| v.is_finite())) {
            return Err(RenderError::InvalidCamera("pose is not finite"));
        }
        Ok(())
    }

    /// Focal length in pixels (equal for x and y: square pixels).
    pub fn focal_px(&self) -> f32 {
        0.5 * self.height as f32 / (0.5 * self.fov_y).tan()
    }

    /// Principal point `(cx, cy)` in pixels (the image centre).
    pub fn principal_point(&self) -> (f32, f32) {
        (0.5 * self.width as f32, 0.5 * self.height as f32)
    }

    /// Projects a world point to `(u, v, depth)`: continuous pixel coordinates (pixel `(i, j)`
    /// spans `[i, i+1) × [j, j+1)`) and the camera-frame depth z. `None` behind the near plane.
    pub fn project(&self, p: &Point3<f32>) -> Option<(f32, f32, f32)> {
        let c = self.pose.inverse_transform_point(p);
        if c.z < self.near {
            return None;
        }
        let f = self.focal_px();
        let (cx, cy) = self.principal_point();
        Some((f * c.x / c.z + cx, f * c.y / c.z + cy, c.z))
    }
}

/// World-from-camera pose looking from `eye` at `target` (camera z forward, y down).
///
/// # Errors
/// [`RenderError::InvalidCamera`] for coincident points, `up` parallel to the view, or
/// non-finite input.
pub fn look_at_pose(
    eye: Point3<f32>,
    target: Point3<f32>,
    up: Vector3<f32>,
) -> Result<Isometry3<f32>, RenderError> {
    if !(eye
        .iter()
        .chain(target.iter())
        .chain(up.iter())
        .all(|v| v.is_finite()))
    {
        return Err(RenderError::InvalidCamera(
            "look_at: non-finite eye, target or up",
        ));
    }
    let fwd = target - eye;
    let d = fwd.norm();
    if d < 1e-6 {
        return Err(RenderError::InvalidCamera(
            "look_at: eye and target coincide",
        ));
    }
    let z = fwd / d;
    let x = z.cross(&up);
    let xn = x.norm();
    if xn < 1e-6 * up.norm().max(1e-30) || xn == 0.0 {
        return Err(RenderError::InvalidCamera(
            "look_at: up is parallel to the view direction",
        ));
    }
    let x = x / xn;
    let y = z.cross(&x);
    let rot = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Ok(Isometry3::from_parts(
        eye.coords.into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Ambient plus one directional light. Intensity of a face with unit normal `n`:
/// `ambient + diffuse · max(0, −n·direction)`, applied to the item colour and clamped to 255.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Ambient intensity (0–1 typical).
    pub ambient: f32,
    /// Direction the light travels (world frame; need not be normalised).
    pub direction: Vector3<f32>,
    /// Diffuse intensity (0–1 typical).
    pub diffuse: f32,
}

impl Default for Lighting {
    /// Soft light from above, slightly from the front-left.
    fn default() -> Self {
        Lighting {
            ambient: 0.45,
            direction: Vector3::new(0.3, 0.2, -1.0),
            diffuse: 0.6,
        }
    }
}

impl Lighting {
    fn validate(&self) -> Result<Vector3<f32>, RenderError> {
        if !(self.ambient.is_finite() && self.ambient >= 0.0) {
            return Err(RenderError::InvalidLighting(
                "ambient must be finite and >= 0",
            ));
        }
        if !(self.diffuse.is_finite() && self.diffuse >= 0.0) {
            return Err(RenderError::InvalidLighting(
                "diffuse must be finite and >= 0",
            ));
        }
        let n = self.direction.norm();
        if !(n.is_finite() && n > 0.0) {
            return Err(RenderError::InvalidLighting(
                "direction must be finite and non-zero",
            ));
        }
        Ok(self.direction / n)
    }
}

/// One mesh instance to draw.
#[derive(Debug, Clone, Copy)]
pub struct DrawItem<'a> {
    /// The mesh, in its own frame.
    pub mesh: &'a TriMesh,
    /// World-from-mesh pose.
    pub pose: Isometry3<f32>,
    /// Base colour (before shading).
    pub color: [u8; 3],
    /// Segmentation id written for its pixels.
    pub id: u16,
}

/// Sub-pixel precision of the snapped vertex coordinates (1/16 pixel).
const SUBPIXEL_BITS: i32 = 4;
const SUBPIXEL: f32 = (1 << SUBPIXEL_BITS) as f32;

/// A projected vertex: fixed-point screen position and 1/z.
#[derive(Debug, Clone, Copy, Default)]
struct ScreenVertex {
    x: i64,
    y: i64,
    inv_z: f32,
}

/// Per-frame constants.
struct Frame {
    width: usize,
    height: usize,
    f: f32,
    cx: f32,
    cy: f32,
    near: f32,
    inv_far: f32,
    /// Guard-band slopes: a camera-space point is inside when `umin·z ≤ x ≤ umax·z` (same for y).
    umin: f32,
    umax: f32,
    vmin: f32,
    vmax: f32,
    light_dir: Vector3<f32>,
    ambient: f32,
    diffuse: f32,
}

impl Frame {
    #[inline]
    fn project(&self, c: &[f32; 3]) -> ScreenVertex {
        let iz = 1.0 / c[2];
        let u = self.f * c[0] * iz + self.cx;
        let v = self.f * c[1] * iz + self.cy;
        // Round to the nearest 1/16 pixel; the offset keeps the value positive so that the
        // truncating cast floors (no libm `round` call). Guard-band coordinates stay far below it.
        const OFFSET: f32 = (1u32 << 19) as f32;
        ScreenVertex {
            x: (u * SUBPIXEL + (OFFSET + 0.5)) as i64 - OFFSET as i64,
            y: (v * SUBPIXEL + (OFFSET + 0.5)) as i64 - OFFSET as i64,
            inv_z: iz,
        }
    }

    /// Outcode of a camera-space point against near plane and guard band (0 = inside).
    #[inline]
    fn outcode(&self, c: &[f32; 3]) -> u8 {
        let z = c[2];
        let mut code = 0;
        if z < self.near {
            code |= 1;
        }
        if c[0] < self.umin * z {
            code |= 2;
        }
        if c[0] > self.umax * z {
            code |= 4;
        }
        if c[1] < self.vmin * z {
            code |= 8;
        }
        if c[1] > self.vmax * z {
            code |= 16;
        }
        code
    }
}

/// Reusable rasterizer state: z-buffer and scratch buffers.
#[derive(Debug, Default, Clone)]
pub struct Rasterizer {
    /// 1/z per pixel; 0 means empty (infinitely far).
    depth: Vec<f32>,
    /// Camera-space vertices of the current item.
    cam_verts: Vec<[f32; 3]>,
    /// Projected vertices of the current item (valid where `codes == 0`).
    screen: Vec<ScreenVertex>,
    /// Outcodes of the current item's vertices.
    codes: Vec<u8>,
    /// Triangles drawn in the last frame (after culling), for diagnostics.
    drawn: usize,
}

impl Rasterizer {
    /// An empty rasterizer; buffers grow on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// The last frame's depth buffer as `1/z` (0 where nothing was drawn), row-major.
    pub fn inverse_depth(&self) -> &[f32] {
        &self.depth
    }

    /// Triangles that reached the fill stage in the last frame (a performance diagnostic).
    pub fn triangles_drawn(&self) -> usize {
        self.drawn
    }

    /// Renders `items` into `rgb` (HWC, `width·height·3`) and `seg` (`width·height`), clearing
    /// both to `background` / `background_id` first. The nearest surface wins each pixel.
    ///
    /// # Errors
    /// [`RenderError::BufferSize`] for buffers of the wrong length,
    /// [`RenderError::InvalidCamera`] / [`RenderError::InvalidLighting`] for bad parameters.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &mut self,
        cam: &PinholeCamera,
        light: &Lighting,
        items: &[DrawItem<'_>],
        background: [u8; 3],
        background_id: u16,
        rgb: &mut [u8],
        seg: &mut [u16],
    ) -> Result<(), RenderError> {
        cam.validate()?;
        let light_dir = light.validate()?;
        let (w, h) = (cam.width, cam.height);
        let n = w * h;
        if rgb.len() != 3 * n {
            return Err(RenderError::BufferSize {
                buffer: "rgb",
                got: rgb.len(),
                expected: 3 * n,
                width: w,
                height: h,
            });
        }
        if seg.len() != n {
            return Err(RenderError::BufferSize {
                buffer: "seg",
                got: seg.len(),
                expected: n,
                width: w,
                height: h,
            });
        }
        // Clear: one row pixel by pixel, then row copies.
        for px in rgb[..3 * w].chunks_exact_mut(3) {
            px.copy_from_slice(&background);
        }
        for r in 1..h {
            rgb.copy_within(..3 * w, 3 * w * r);
        }
        seg.fill(background_id);
        self.depth.clear();
        self.depth.resize(n, 0.0);
        self.drawn = 0;

        let f = cam.focal_px();
        let (cx, cy) = cam.principal_point();
        // Guard band: one image size beyond each border, keeping fixed-point values small.
        let gx = w.max(h) as f32;
        let frame = Frame {
            width: w,
            height: h,
            f,
            cx,
            cy,
            near: cam.near,
            inv_far: 1.0 / cam.far,
            umin: (-gx - cx) / f,
            umax: (w as f32 + gx - cx) / f,
            vmin: (-gx - cy) / f,
            vmax: (h as f32 + gx - cy) / f,
            light_dir,
            ambient: light.ambient,
            diffuse: light.diffuse,
        };
        // Frustum half-slopes of the visible image, for culling whole items.
        let (tx0, tx1) = (-cx / f, (w as f32 - cx) / f);
        let (ty0, ty1) = (-cy / f, (h as f32 - cy) / f);
        let planes = frustum_planes(tx0, tx1, ty0, ty1);
        let cam_inv = cam.pose.inverse();

        for item in items {
            let cam_from_item = cam_inv * item.pose;
            let (c, r) = item.mesh.bounding_sphere();
            let sc = cam_from_item * Point3::new(c[0], c[1], c[2]);
            if sc.z + r < cam.near || sc.z - r > cam.far {
                continue;
            }
            if planes.iter().any(|p| p.dot(&sc.coords) > r) {
                continue;
            }
            self.draw_item(&frame, item, &cam_from_item, rgb, seg);
        }
        Ok(())
    }

    fn draw_item(
        &mut self,
        fr: &Frame,
        item: &DrawItem<'_>,
        cam_from_item: &Isometry3<f32>,
        rgb: &mut [u8],
        seg: &mut [u16],
    ) {
        let mesh = item.mesh;
        let rot = cam_from_item.rotation.to_rotation_matrix().into_inner();
        let t = cam_from_item.translation.vector;
        let nv = mesh.positions().len();
        self.cam_verts.clear();
        self.screen.clear();
        self.codes.clear();
        let mut all_in = true;
        for p in mesh.positions() {
            let c = [
                rot[(0, 0)] * p[0] + rot[(0, 1)] * p[1] + rot[(0, 2)] * p[2] + t.x,
                rot[(1, 0)] * p[0] + rot[(1, 1)] * p[1] + rot[(1, 2)] * p[2] + t.y,
                rot[(2, 0)] * p[0] + rot[(2, 1)] * p[1] + rot[(2, 2)] * p[2] + t.z,
            ];
            let code = fr.outcode(&c);
            all_in &= code == 0;
            self.codes.push(code);
            self.screen.push(if code == 0 {
                fr.project(&c)
            } else {
                ScreenVertex::default()
            });
            self.cam_verts.push(c);
        }
        debug_assert_eq!(self.screen.len(), nv);
        // Light direction in the mesh frame, so the stored normals need no rotation.
        let light = item.pose.rotation.inverse_transform_vector(&fr.light_dir);
        let shade = Shade {
            light,
            ambient: fr.ambient,
            diffuse: fr.diffuse,
            color: item.color,
        };
        let closed = mesh.is_closed();
        for (ti, tri) in mesh.indices().iter().enumerate() {
            let [i0, i1, i2] = tri.map(|i| i as usize);
            let (c0, c1, c2) = (self.codes[i0], self.codes[i1], self.codes[i2]);
            if c0 & c1 & c2 != 0 {
                continue; // all three outside the same plane
            }
            let n = mesh.normals()[ti];
            if all_in || (c0 | c1 | c2) == 0 {
                let (a, b, c) = (self.screen[i0], self.screen[i1], self.screen[i2]);
                self.fill(fr, [a, b, c], closed, n, &shade, item.id, rgb, seg);
            } else {
                let poly = clip_polygon(
                    fr,
                    [self.cam_verts[i0], self.cam_verts[i1], self.cam_verts[i2]],
                );
                if poly.len < 3 {
                    continue;
                }
                let v0 = fr.project(&poly.v[0]);
                for k in 1..poly.len - 1 {
                    let v1 = fr.project(&poly.v[k]);
                    let v2 = fr.project(&poly.v[k + 1]);
                    self.fill(fr, [v0, v1, v2], closed, n, &shade, item.id, rgb, seg);
                }
            }
        }
    }

    /// Culls and bounds one screen triangle (vertices in any winding), then rasterizes it if
    /// it covers a pixel centre. Inlined: most triangles end here.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn fill(
        &mut self,
        fr: &Frame,
        [a, b, c]: [ScreenVertex; 3],
        cull_back: bool,
        normal: [f32; 3],
        shade: &Shade,
        id: u16,
        rgb: &mut [u8],
        seg: &mut [u16],
    ) {
        // Signed doubled area in fixed point; with y down, front faces (CCW from outside) have
        // negative area.
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        let front = area < 0;
        if area == 0 || (cull_back && !front) {
            return;
        }
        // Orient so that the area is positive (inside: all edge functions ≥ 0).
        let (b, c, area) = if front { (c, b, -area) } else { (b, c, area) };

        // Pixel-centre bounding box: centres at (i + 0.5)·16 in fixed point; the first pixel
        // whose centre is ≥ min is ceil((min − 8)/16) (arithmetic shifts floor).
        let half = 1i64 << (SUBPIXEL_BITS - 1);
        let up = (1i64 << SUBPIXEL_BITS) - 1;
        let minx = a.x.min(b.x).min(c.x);
        let maxx = a.x.max(b.x).max(c.x);
        let miny = a.y.min(b.y).min(c.y);
        let maxy = a.y.max(b.y).max(c.y);
        let x0 = ((minx - half + up) >> SUBPIXEL_BITS).max(0);
        let x1 = ((maxx - half) >> SUBPIXEL_BITS).min(fr.width as i64 - 1);
        let y0 = ((miny - half + up) >> SUBPIXEL_BITS).max(0);
        let y1 = ((maxy - half) >> SUBPIXEL_BITS).min(fr.height as i64 - 1);
        if x0 > x1 || y0 > y1 {
            return;
        }
        self.drawn += 1;
        // Two-sided lighting: a back face seen on an open mesh is lit as if facing the camera.
        let color = shade.color(normal, front);
        self.raster(fr, [a, b, c], area, [x0, x1, y0, y1], color, id, rgb, seg);
    }

    /// Fills a positively oriented screen triangle within its pixel box.
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    fn raster(
        &mut self,
        fr: &Frame,
        [a, b, c]: [ScreenVertex; 3],
        area: i64,
        [x0, x1, y0, y1]: [i64; 4],
        color: [u8; 3],
        id: u16,
        rgb: &mut [u8],
        seg: &mut [u16],
    ) {
        let s = 1i64 << SUBPIXEL_BITS;
        let half = s / 2;
        // Edge function of edge p→q at point r: (q−p) × (r−p); ≥ 0 inside for positive area.
        // Top-left rule: a pixel centre exactly on an edge belongs to the triangle only if the
        // edge is a top edge (horizontal, interior below: dy = 0, dx > 0) or a left edge
        // (interior to the right: dy < 0); other edges get a −1 bias (E > 0 required).
        let edge = |p: ScreenVertex, q: ScreenVertex| {
            let dx = q.x - p.x;
            let dy = q.y - p.y;
            let top_left = (dy == 0 && dx > 0) || dy < 0;
            (dx, dy, if top_left { 0 } else { -1 })
        };
        let e = [edge(b, c), edge(c, a), edge(a, b)];
        let org = [b, c, a];
        let px0 = x0 * s + half;
        let py0 = y0 * s + half;
        let mut row = [0i64; 3];
        for k in 0..3 {
            let (dx, dy, bias) = e[k];
            row[k] = dx * (py0 - org[k].y) - dy * (px0 - org[k].x) + bias;
        }
        // Depth plane 1/z over pixel coordinates, from the three (snapped) vertices.
        let to_px = 1.0 / SUBPIXEL;
        let (ax, ay) = (a.x as f32 * to_px, a.y as f32 * to_px);
        let (bx, by) = (b.x as f32 * to_px, b.y as f32 * to_px);
        let (cxp, cyp) = (c.x as f32 * to_px, c.y as f32 * to_px);
        let area_px = area as f32 * to_px * to_px;
        let (za, zb, zc) = (a.inv_z, b.inv_z, c.inv_z);
        // Barycentric gradients: z = za + (zb−za)·β + (zc−za)·γ with β, γ from the edges.
        let d_b = zb - za;
        let d_c = zc - za;
        let gx = (d_b * (cyp - ay) - d_c * (by - ay)) / area_px;
        let gy = (d_c * (bx - ax) - d_b * (cxp - ax)) / area_px;
        let w = fr.width;
        // Wide triangles: compute each row's covered span exactly from the edge functions and
        // fill it without per-pixel tests; narrow ones: test every pixel of the box.
        let wide = x1 - x0 >= 4;
        let steps = [e[0].1 * s, e[1].1 * s, e[2].1 * s];
        let inv_steps = steps.map(|a| if a != 0 { 1.0 / a as f64 } else { 0.0 });
        for y in y0..=y1 {
            let row_off = y as usize * w;
            let fy = y as f32 + 0.5;
            if wide {
                // Edge k at pixel x: row[k] − steps[k]·(x − x0) ≥ 0.
                let (mut xa, mut xb) = (x0, x1);
                for k in 0..3 {
                    let (a, r) = (steps[k], row[k]);
                    if a > 0 {
                        xb = xb.min(x0 + floor_div(r, a, inv_steps[k]));
                    } else if a < 0 {
                        xa = xa.max(x0 - floor_div(r, -a, -inv_steps[k]));
                    } else if r < 0 {
                        xb = xa - 1;
                    }
                }
                if xa <= xb {
                    let mut iz = za + gx * (xa as f32 + 0.5 - ax) + gy * (fy - ay);
                    let depth = &mut self.depth[row_off + xa as usize..=row_off + xb as usize];
                    let segr = &mut seg[row_off + xa as usize..=row_off + xb as usize];
                    let rgbr =
                        &mut rgb[3 * (row_off + xa as usize)..3 * (row_off + xb as usize + 1)];
                    for ((d, sg), px) in depth.iter_mut().zip(segr).zip(rgbr.chunks_exact_mut(3)) {
                        if iz > *d && iz > fr.inv_far {
                            *d = iz;
                            *sg = id;
                            px.copy_from_slice(&color);
                        }
                        iz += gx;
                    }
                }
            } else {
                let mut ev = row;
                let mut iz = za + gx * (x0 as f32 + 0.5 - ax) + gy * (fy - ay);
                for x in x0..=x1 {
                    if (ev[0] | ev[1] | ev[2]) >= 0 && iz > fr.inv_far {
                        let idx = row_off + x as usize;
                        if iz > self.depth[idx] {
                            self.depth[idx] = iz;
                            seg[idx] = id;
                            rgb[3 * idx..3 * idx + 3].copy_from_slice(&color);
                        }
                    }
                    for k in 0..3 {
                        ev[k] -= steps[k];
                    }
                    iz += gx;
                }
            }
            for k in 0..3 {
                row[k] += e[k].0 * s;
            }
        }
    }
}

/// `floor(r / a)` for `a > 0`, exact: a float estimate (`inv ≈ 1/a`) fixed up with integer
/// checks, avoiding a 64-bit integer division per row.
#[inline]
fn floor_div(r: i64, a: i64, inv: f64) -> i64 {
    let mut q = (r as f64 * inv) as i64;
    while q * a > r {
        q -= 1;
    }
    while (q + 1) * a <= r {
        q += 1;
    }
    q
}

/// Flat Lambert shading of one item.
struct Shade {
    /// Light direction in the mesh frame (unit).
    light: Vector3<f32>,
    ambient: f32,
    diffuse: f32,
    color: [u8; 3],
}

impl Shade {
    #[inline]
    fn color(&self, n: [f32; 3], front: bool) -> [u8; 3] {
        let d = n[0] * self.light.x + n[1] * self.light.y + n[2] * self.light.z;
        let d = if front { -d } else { d };
        let k = self.ambient + self.diffuse * d.max(0.0);
        self.color.map(|c| (c as f32 * k).min(255.0) as u8)
    }
}

/// Inward-facing test planes of the visible frustum through the camera origin: a point `p`
/// (camera frame) is outside a plane when `plane · p > 0`; a sphere when `plane · c > r`.
fn frustum_planes(tx0: f32, tx1: f32, ty0: f32, ty1: f32) -> [Vector3<f32>; 4] {
    let n = |v: Vector3<f32>| v / v.norm();
    [
        n(Vector3::new(-1.0, 0.0, tx0)), // x < tx0·z
        n(Vector3::new(1.0, 0.0, -tx1)), // x > tx1·z
        n(Vector3::new(0.0, -1.0, ty0)), // y < ty0·z
        n(Vector3::new(0.0, 1.0, -ty1)), // y > ty1·z
    ]
}

/// A small polygon (a triangle clipped by up to 5 planes has at most 8 vertices).
struct Poly {
    v: [[f32; 3]; 9],
    len: usize,
}

/// Sutherland–Hodgman clipping of a camera-space triangle against the near plane and the
/// guard band.
fn clip_polygon(fr: &Frame, tri: [[f32; 3]; 3]) -> Poly {
    let mut cur = Poly {
        v: [[0.0; 3]; 9],
        len: 3,
    };
    cur.v[..3].copy_from_slice(&tri);
    // Plane k as a signed distance, ≥ 0 inside.
    let dist = |k: usize, p: &[f32; 3]| match k {
        0 => p[2] - fr.near,
        1 => p[0] - fr.umin * p[2],
        2 => fr.umax * p[2] - p[0],
        3 => p[1] - fr.vmin * p[2],
        _ => fr.vmax * p[2] - p[1],
    };
    for k in 0..5 {
        if cur.len == 0 {
            break;
        }
        let mut out = Poly {
            v: [[0.0; 3]; 9],
            len: 0,
        };
        for i in 0..cur.len {
            let p = cur.v[i];
            let q = cur.v[(i + 1) % cur.len];
            let (dp, dq) = (dist(k, &p), dist(k, &q));
            if dp >= 0.0 && out.len < 9 {
                out.v[out.len] = p;
                out.len += 1;
            }
            if (dp >= 0.0) != (dq >= 0.0) && out.len < 9 {
                let t = dp / (dp - dq);
                out.v[out.len] = [
                    p[0] + t * (q[0] - p[0]),
                    p[1] + t * (q[1] - p[1]),
                    p[2] + t * (q[2] - p[2]),
                ];
                out.len += 1;
            }
        }
        cur = out;
    }
    // The near plane guarantees z ≥ near > 0 for projection; guard against rounding.
    for v in cur.v[..cur.len].iter_mut() {
        v[2] = v[2].max(fr.near);
    }
    cur
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(h: f32) -> TriMesh {
        TriMesh::cuboid([h, h, h]).unwrap()
    }

    /// Camera at the origin looking along world +z (identity pose).
    fn front_cam(w: usize, h: usize, fov_deg: f32) -> PinholeCamera {
        PinholeCamera::new(w, h, fov_deg.to_radians(), Isometry3::identity()).unwrap()
    }

    fn render(cam: &PinholeCamera, items: &[DrawItem<'_>]) -> (Vec<u8>, Vec<u16>) {
        let mut rgb = vec![0u8; cam.width * cam.height * 3];
        let mut seg = vec![0u16; cam.width * cam.height];
        Rasterizer::new()
            .render(
                cam,
                &Lighting::default(),
                items,
                [1, 2, 3],
                9,
                &mut rgb,
                &mut seg,
            )
            .unwrap();
        (rgb, seg)
    }

    #[test]
    fn cube_covers_its_hand_computed_projection() {
        // fov 90°, 64×64: f = 32 px, centre (32, 32). A cube of half size 0.25 at z = 2 has its
        // front face at z = 1.75: it spans ±0.25/1.75·32 = ±4.571 px → pixel centres 28..35
        // (centres 27.5 and 36.5 fall outside 27.43..36.57? 27.5 > 27.43 → inside).
        let cam = front_cam(64, 64, 90.0);
        let m = cube(0.25);
        let item = DrawItem {
            mesh: &m,
            pose: Isometry3::translation(0.0, 0.0, 2.0),
            color: [200, 100, 50],
            id: 7,
        };
        let (rgb, seg) = render(&cam, &[item]);
        let half = 0.25 / 1.75 * 32.0;
        for j in 0..64 {
            for i in 0..64 {
                let (u, v) = (i as f32 + 0.5, j as f32 + 0.5);
                let inside = (u - 32.0).abs() < half && (v - 32.0).abs() < half;
                let got = seg[j * 64 + i];
                assert_eq!(got == 7, inside, "pixel ({i},{j}) = {got}");
                if !inside {
                    assert_eq!(&rgb[3 * (j * 64 + i)..3 * (j * 64 + i) + 3], &[1, 2, 3]);
                }
            }
        }
        // The front face (normal −z toward the camera) is shaded: the light goes mostly −z in
        // world, so the front face is lit by ambient only here: 0.45 × colour.
        let c = &rgb[3 * (32 * 64 + 32)..3 * (32 * 64 + 32) + 3];
        assert_eq!(c, &[90, 45, 22]);
    }

    #[test]
    fn nearer_item_wins_whatever_the_order() {
        let cam = front_cam(32, 32, 60.0);
        let m = cube(0.2);
        let near = DrawItem {
            mesh: &m,
            pose: Isometry3::translation(0.0, 0.0, 1.5),
            color: [255, 0, 0],
            id: 1,
        };
        let far = DrawItem {
            mesh: &m,
            pose: Isometry3::translation(0.1, 0.0, 2.0),
            color: [0, 255, 0],
            id: 2,
        };
        let (_, a) = render(&cam, &[near, far]);
        let (_, b) = render(&cam, &[far, near]);
        assert_eq!(a, b);
        assert_eq!(a[16 * 32 + 16], 1);
        assert!(a.contains(&2), "the far cube peeks out on the right");
    }

    #[test]
    fn non_square_images_keep_square_pixels() {
        // 96×48, fov_y 90°: f = 24 px, centre (48, 24). A cube at x offset 1 m, z 3 m.
        let cam = front_cam(96, 48, 90.0);
        let m = cube(0.2);
        let item = DrawItem {
            mesh: &m,
            pose: Isometry3::translation(1.0, 0.0, 3.0),
            color: [9, 9, 9],
            id: 3,
        };
        let (_, seg) = render(&cam, &[item]);
        let (mut n, mut su, mut sv) = (0.0, 0.0, 0.0);
        for j in 0..48 {
            for i in 0..96 {
                if seg[j * 96 + i] == 3 {
                    n += 1.0;
                    su += i as f32 + 0.5;
                    sv += j as f32 + 0.5;
                }
            }
        }
        assert!(n > 0.0);
        // Centroid near the projection of the centre: u = 24·1/3 + 48 = 56, v = 24 (the side face
        // visible on the left shifts it slightly toward the image centre).
        assert!((su / n - 56.0).abs() < 1.5, "{}", su / n);
        assert!((sv / n - 24.0).abs() < 0.5, "{}", sv / n);
        let p = cam.project(&Point3::new(1.0, 0.0, 3.0)).unwrap();
        assert!((p.0 - 56.0).abs() < 1e-4 && (p.1 - 24.0).abs() < 1e-4);
    }

    #[test]
    fn triangle_crossing_the_near_plane_is_clipped() {
        // A large floor quad from behind the camera to far ahead (two-sided, open mesh), seen
        // from 0.3 m above: it must fill the lower half of the image and nothing else.
        let quad = TriMesh::new(
            vec![
                [-5.0, -5.0, 0.0],
                [5.0, -5.0, 0.0],
                [5.0, 5.0, 0.0],
                [-5.0, 5.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        let cam = PinholeCamera::look_at(
            Point3::new(0.0, 0.0, 0.3),
            Point3::new(1.0, 0.0, 0.3),
            Vector3::z(),
            80f32.to_radians(),
            40,
            30,
        )
        .unwrap();
        let item = DrawItem {
            mesh: &quad,
            pose: Isometry3::identity(),
            color: [100, 100, 100],
            id: 5,
        };
        let (_, seg) = render(&cam, &[item]);
        // Horizon at the image centre row (v = 15); the far edge at x = 5 m projects to
        // v = 15 + f·0.3/5 (≈ 1.1 px below), beyond which the floor ends.
        let f = cam.focal_px();
        let v_far = 15.0 + f * 0.3 / 5.0;
        for j in 0..30 {
            for i in 0..40 {
                let v = j as f32 + 0.5;
                let got = seg[j * 40 + i];
                if v > v_far + 0.6 {
                    assert_eq!(got, 5, "({i},{j}) should be floor");
                } else if v < 15.0 {
                    assert_eq!(got, 9, "({i},{j}) should be background");
                }
            }
        }
    }

    #[test]
    fn cube_around_the_camera_and_behind_it() {
        // Camera inside a large cube: closed mesh, all faces back-facing from inside → culled,
        // nothing drawn. A cube straddling the near plane renders without panicking.
        let cam = front_cam(16, 16, 90.0);
        let big = cube(1.0);
        let (_, seg) = render(
            &cam,
            &[DrawItem {
                mesh: &big,
                pose: Isometry3::identity(),
                color: [1, 1, 1],
                id: 4,
            }],
        );
        assert!(seg.iter().all(|&s| s == 9));
        let small = cube(0.05);
        let pose = Isometry3::translation(0.0, 0.0, 0.03);
        let (_, seg) = render(
            &cam,
            &[DrawItem {
                mesh: &small,
                pose,
                color: [1, 1, 1],
                id: 4,
            }],
        );
        // Its far face (z = 0.08) is culled as a back face, its front face is cut by the near
        // plane; the side faces cover the border: some pixels, and nothing out of range.
        assert!(seg.iter().all(|&s| s == 9 || s == 4));
        let behind = Isometry3::translation(0.0, 0.0, -2.0);
        let (_, seg) = render(
            &cam,
            &[DrawItem {
                mesh: &small,
                pose: behind,
                color: [1, 1, 1],
                id: 4,
            }],
        );
        assert!(seg.iter().all(|&s| s == 9));
    }

    #[test]
    fn shared_edges_leave_no_gaps_and_no_overlap() {
        // A fan of thin triangles around a centre inside a square: every pixel of the square
        // is covered exactly once (counted via a second pass with additive ids).
        let n = 37;
        let mut pos = vec![[0.013f32, -0.021, 0.0]];
        for k in 0..n {
            let a = core::f32::consts::TAU * k as f32 / n as f32;
            pos.push([a.cos(), a.sin(), 0.0]);
        }
        let tris: Vec<[u32; 3]> = (0..n).map(|k| [0, 1 + k, 1 + (k + 1) % n]).collect();
        let disc = TriMesh::new(pos, tris.clone()).unwrap();
        let cam = front_cam(48, 48, 60.0);
        let pose = Isometry3::translation(0.0, 0.0, 2.5);
        let (_, seg) = render(
            &cam,
            &[DrawItem {
                mesh: &disc,
                pose,
                color: [5, 5, 5],
                id: 1,
            }],
        );
        // Count coverage per pixel by rendering each triangle alone.
        let mut count = vec![0u32; 48 * 48];
        for t in &tris {
            let single = TriMesh::new(disc.positions().to_vec(), vec![*t]).unwrap();
            let (_, s) = render(
                &cam,
                &[DrawItem {
                    mesh: &single,
                    pose,
                    color: [5, 5, 5],
                    id: 1,
                }],
            );
            for (c, &v) in count.iter_mut().zip(&s) {
                *c += (v == 1) as u32;
            }
        }
        for (i, (&c, &s)) in count.iter().zip(&seg).enumerate() {
            assert!(c <= 1, "pixel {i} covered {c} times");
            assert_eq!(c == 1, s == 1, "pixel {i}");
        }
        // And the interior is solid: the disc's inscribed square has no holes.
        let f = cam.focal_px();
        let r = 0.95 * (core::f32::consts::PI / n as f32).cos() / 2.5 * f;
        for j in 0..48 {
            for i in 0..48 {
                let (u, v) = (i as f32 + 0.5 - 24.0, j as f32 + 0.5 - 24.0);
                if u * u + v * v < r * r {
                    assert_eq!(seg[j * 48 + i], 1, "hole at ({i},{j})");
                }
            }
        }
    }

    #[test]
    fn wrong_buffer_sizes_and_bad_parameters_are_errors() {
        let cam = front_cam(8, 4, 60.0);
        let mut r = Rasterizer::new();
        let l = Lighting::default();
        let mut rgb = vec![0u8; 8 * 4 * 3];
        let mut seg = vec![0u16; 8 * 4];
        assert!(matches!(
            r.render(&cam, &l, &[], [0; 3], 0, &mut rgb[..95], &mut seg),
            Err(RenderError::BufferSize { buffer: "rgb", .. })
        ));
        assert!(matches!(
            r.render(&cam, &l, &[], [0; 3], 0, &mut rgb, &mut seg[..31]),
            Err(RenderError::BufferSize { buffer: "seg", .. })
        ));
        let bad_light = Lighting {
            direction: Vector3::zeros(),
            ..l
        };
        assert!(r
            .render(&cam, &bad_light, &[], [0; 3], 0, &mut rgb, &mut seg)
            .is_err());
        assert!(PinholeCamera::new(0, 4, 1.0, Isometry3::identity()).is_err());
        assert!(PinholeCamera::new(4, 4, f32::NAN, Isometry3::identity()).is_err());
        let p = Point3::new(1.0, 2.0, 3.0);
        assert!(PinholeCamera::look_at(p, p, Vector3::z(), 1.0, 4, 4).is_err());
        assert!(
            PinholeCamera::look_at(p, Point3::new(1.0, 2.0, 0.0), Vector3::z(), 1.0, 4, 4).is_err()
        );
    }

    #[test]
    fn look_at_points_the_optical_axis_at_the_target() {
        let eye = Point3::new(1.2, -0.4, 0.8);
        let target = Point3::new(0.4, 0.1, 0.0);
        let cam = PinholeCamera::look_at(eye, target, Vector3::z(), 1.2, 64, 48).unwrap();
        let (u, v, d) = cam.project(&target).unwrap();
        assert!((u - 32.0).abs() < 1e-3 && (v - 24.0).abs() < 1e-3);
        assert!((d - (target - eye).norm()).abs() < 1e-5);
        // A point above the target appears above the centre (smaller v).
        let (_, v2, _) = cam
            .project(&(target + Vector3::new(0.0, 0.0, 0.1)))
            .unwrap();
        assert!(v2 < v);
    }

    /// Mesh index, pose, colour, id.
    type ItemSpec = (usize, Isometry3<f32>, [u8; 3], u16);

    /// A scene like the env's (3,2) … (5,4) layouts, for timing and a smoke check.
    fn tabletop() -> (Vec<TriMesh>, Vec<ItemSpec>, Isometry3<f32>) {
        use crate::gripper::GripperModel;
        use crate::kinematics::{PandaKinematics, REST_POSTURE};
        let k = PandaKinematics::panda();
        let g = GripperModel::robotiq_2f140();
        let mut q = REST_POSTURE;
        q[1] += 0.3;
        q[3] += 0.2;
        let links = k.link_poses(&q);
        let flange = k.forward(&q);
        let cast = |t: &Isometry3<f64>| -> Isometry3<f32> { t.cast::<f32>() };
        let mut meshes: Vec<TriMesh> = crate::mesh::panda_link_meshes().unwrap().into();
        let gm = crate::mesh::gripper_meshes(&g).unwrap();
        let mut items = Vec::new();
        for (i, l) in links.iter().enumerate() {
            items.push((i, cast(l), [230, 230, 230], 2 + i as u16));
        }
        let palm = meshes.len();
        meshes.push(gm.palm);
        meshes.push(gm.fingers[0].clone());
        meshes.push(gm.fingers[1].clone());
        items.push((palm, cast(&g.base(&flange)), [60, 60, 60], 10));
        let fingers = g.finger_poses(&flange, 0.08);
        items.push((palm + 1, cast(&fingers[0]), [40, 40, 40], 11));
        items.push((palm + 2, cast(&fingers[1]), [40, 40, 40], 12));
        let table = meshes.len();
        meshes.push(TriMesh::cuboid([0.6, 0.8, 0.02]).unwrap());
        items.push((
            table,
            Isometry3::translation(0.45, 0.0, -0.02),
            [150, 120, 90],
            1,
        ));
        let cube = meshes.len();
        meshes.push(TriMesh::cuboid([0.02; 3]).unwrap());
        let plate = meshes.len();
        meshes.push(TriMesh::cylinder(0.055, 0.005, 24).unwrap());
        for i in 0..5 {
            let p = Isometry3::translation(0.38 + 0.06 * i as f32, -0.2 + 0.1 * i as f32, 0.02);
            items.push((cube, p, [200, 30 * i as u8, 40], 32 + i as u16));
        }
        for i in 0..4 {
            let p = Isometry3::translation(0.6 - 0.07 * i as f32, 0.22 - 0.14 * i as f32, 0.005);
            items.push((plate, p, [40, 200, 30 * i as u8], 37 + i as u16));
        }
        let tcp = cast(&g.tcp(&flange));
        (meshes, items, tcp)
    }

    fn tabletop_cameras(w: usize, h: usize, tcp: &Isometry3<f32>) -> [PinholeCamera; 2] {
        let base = PinholeCamera::look_at(
            Point3::new(0.05, 0.52, 0.50),
            Point3::new(0.47, 0.0, 0.0),
            Vector3::z(),
            90f32.to_radians(),
            w,
            h,
        )
        .unwrap();
        let local = look_at_pose(
            Point3::new(-0.10, 0.0, -0.10),
            Point3::new(0.0, 0.0, 0.12),
            -Vector3::x(),
        )
        .unwrap();
        let wrist = PinholeCamera::new(w, h, 90f32.to_radians(), tcp * local).unwrap();
        [base, wrist]
    }

    fn draw_items<'a>(meshes: &'a [TriMesh], spec: &[ItemSpec]) -> Vec<DrawItem<'a>> {
        spec.iter()
            .map(|&(m, pose, color, id)| DrawItem {
                mesh: &meshes[m],
                pose,
                color,
                id,
            })
            .collect()
    }

    #[test]
    fn tabletop_views_show_robot_objects_and_table() {
        let (meshes, spec, tcp) = tabletop();
        let items = draw_items(&meshes, &spec);
        for cam in tabletop_cameras(64, 64, &tcp) {
            let (_, seg) = render(&cam, &items);
            let count = |f: &dyn Fn(u16) -> bool| seg.iter().filter(|&&s| f(s)).count();
            assert!(count(&|s| s == 1) > 200, "table visible");
            assert!(count(&|s| (2..=12).contains(&s)) > 20, "robot visible");
            assert!(count(&|s| s >= 32) > 20, "objects visible");
        }
    }

    /// CPU time of this thread in seconds (Linux `schedstat`; wall time elsewhere), so that
    /// timings on a busy machine are not inflated by waiting for a core.
    fn thread_cpu_time(start: &std::time::Instant) -> f64 {
        std::fs::read_to_string("/proc/thread-self/schedstat")
            .ok()
            .and_then(|t| t.split_whitespace().next()?.parse::<f64>().ok())
            .map(|ns| ns * 1e-9)
            .unwrap_or_else(|| start.elapsed().as_secs_f64())
    }

    /// Timing (not a timed test): `cargo test --release -p docir-sim --lib render_timing --
    /// --ignored --nocapture`. Prints the median CPU time per render of 7 batches.
    #[test]
    #[ignore]
    fn render_timing() {
        let (meshes, spec, tcp) = tabletop();
        let all = draw_items(&meshes, &spec);
        let groups: [(&str, Vec<DrawItem<'_>>); 4] = [
            ("all", all.clone()),
            ("table", all.iter().filter(|i| i.id == 1).copied().collect()),
            (
                "robot",
                all.iter()
                    .filter(|i| (2..32).contains(&i.id))
                    .copied()
                    .collect(),
            ),
            (
                "objects",
                all.iter().filter(|i| i.id >= 32).copied().collect(),
            ),
        ];
        let start = std::time::Instant::now();
        for (w, h) in [(64, 64), (128, 128)] {
            let cams = tabletop_cameras(w, h, &tcp);
            let mut r = Rasterizer::new();
            let mut rgb = vec![0u8; w * h * 3];
            let mut seg = vec![0u16; w * h];
            let l = Lighting::default();
            for (name, cam) in ["base", "wrist"].iter().zip(&cams) {
                for (group, items) in &groups {
                    let tris: usize = items.iter().map(|i| i.mesh.triangle_count()).sum();
                    let mut samples = Vec::new();
                    for _ in 0..7 {
                        let n = 1000;
                        let t0 = thread_cpu_time(&start);
                        for _ in 0..n {
                            r.render(cam, &l, items, [0; 3], 0, &mut rgb, &mut seg)
                                .unwrap();
                        }
                        samples.push((thread_cpu_time(&start) - t0) / n as f64 * 1e6);
                    }
                    samples.sort_by(f64::total_cmp);
                    println!(
                        "{w}x{h} {name} {group}: median {:.1} us/render ({} items, {tris} triangles, {} filled)",
                        samples[3],
                        items.len(),
                        r.triangles_drawn()
                    );
                }
            }
        }
    }
}
