//! Camera rendering glue: the draw list of the scene (table, arm links, gripper, objects) and
//! the two cameras (base: fixed in the world; wrist: fixed in the TCP frame).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{EpisodeLook, View};
use crate::config::{CameraConfig, EnvConfig};
use crate::contact::prism_points;
use crate::error::SimError;
use crate::gripper::GripperModel;
use crate::mesh::{gripper_meshes, panda_link_meshes, TriMesh};
use crate::render::{DrawItem, Lighting, PinholeCamera, Rasterizer};
use crate::scene::{
    Object, Shape, HAND_ID, LEFT_FINGER_ID, LINK_ID_BASE, RIGHT_FINGER_ID, TABLE_ID,
};

/// What a frame shows.
pub(crate) struct SceneRef<'a> {
    pub links: &'a [Isometry3<f64>; 8],
    pub flange: Isometry3<f64>,
    pub opening: f64,
    pub objects: &'a [Object],
    pub look: &'a EpisodeLook,
}

/// Reusable render state for both cameras.
pub(crate) struct Views {
    width: usize,
    height: usize,
    raster: Rasterizer,
    links: [TriMesh; 8],
    palm: TriMesh,
    fingers: [TriMesh; 2],
    table: TriMesh,
    table_pose: Isometry3<f32>,
    objects: Vec<(Shape, TriMesh)>,
    colours: Colours,
    rgb: [Vec<u8>; 2],
    seg: [Vec<u16>; 2],
}

#[derive(Clone, Copy)]
struct Colours {
    table: [u8; 3],
    background: [u8; 3],
    robot: [u8; 3],
    fingers: [u8; 3],
}

fn mesh_err(e: impl core::fmt::Display) -> SimError {
    SimError::Assets(e.to_string())
}

/// A UV sphere.
fn sphere_mesh(r: f32) -> Result<TriMesh, SimError> {
    let (rings, segs) = (6u32, 10u32);
    let mut pos = vec![[0.0, 0.0, r], [0.0, 0.0, -r]];
    for i in 1..rings {
        let th = core::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..segs {
            let ph = core::f32::consts::TAU * j as f32 / segs as f32;
            pos.push([
                r * th.sin() * ph.cos(),
                r * th.sin() * ph.sin(),
                r * th.cos(),
            ]);
        }
    }
    let v = |i: u32, j: u32| 2 + (i - 1) * segs + (j % segs);
    let mut idx = Vec::new();
    for j in 0..segs {
        idx.push([0, v(1, j), v(1, j + 1)]);
        idx.push([1, v(rings - 1, j + 1), v(rings - 1, j)]);
    }
    for i in 1..rings - 1 {
        for j in 0..segs {
            idx.push([v(i, j), v(i + 1, j), v(i + 1, j + 1)]);
            idx.push([v(i, j), v(i + 1, j + 1), v(i, j + 1)]);
        }
    }
    TriMesh::new(pos, idx).map_err(mesh_err)
}

/// A triangular prism (z up).
fn prism_mesh(r: f64, h: f64) -> Result<TriMesh, SimError> {
    let pts = prism_points(r, h);
    let pos: Vec<[f32; 3]> = pts
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    let idx = vec![
        [0, 2, 1],
        [3, 4, 5],
        [0, 1, 4],
        [0, 4, 3],
        [1, 2, 5],
        [1, 5, 4],
        [2, 0, 3],
        [2, 3, 5],
    ];
    TriMesh::new(pos, idx).map_err(mesh_err)
}

fn object_mesh(shape: &Shape) -> Result<TriMesh, SimError> {
    let f = |v: f64| v as f32;
    match *shape {
        Shape::Cube { half } => TriMesh::cuboid([f(half); 3]).map_err(mesh_err),
        Shape::Cuboid { half } => {
            TriMesh::cuboid([f(half[0]), f(half[1]), f(half[2])]).map_err(mesh_err)
        }
        Shape::Cylinder {
            radius,
            half_height,
        } => TriMesh::cylinder(f(radius), f(half_height), 20).map_err(mesh_err),
        Shape::Sphere { radius } => sphere_mesh(f(radius)),
        Shape::Prism {
            radius,
            half_height,
        } => prism_mesh(radius, half_height),
    }
}

fn camera(
    cam: &CameraConfig,
    frame: &Isometry3<f64>,
    eye: [f64; 3],
    look_at: [f64; 3],
    cfg: &EnvConfig,
) -> Option<PinholeCamera> {
    let e = frame * Point3::from(eye);
    let t = frame * Point3::from(look_at);
    let u = frame.rotation * Vector3::from(cam.up);
    let mut c = PinholeCamera::look_at(
        e.cast::<f32>(),
        t.cast::<f32>(),
        u.cast::<f32>(),
        cam.fov_deg.to_radians() as f32,
        cfg.width,
        cfg.height,
    )
    .ok()?;
    c.near = cfg.cameras.near as f32;
    c.far = cfg.cameras.far as f32;
    Some(c)
}

impl Views {
    pub fn new(cfg: &EnvConfig, gripper: &GripperModel) -> Result<Self, SimError> {
        let links = panda_link_meshes().map_err(mesh_err)?;
        let g = gripper_meshes(gripper).map_err(mesh_err)?;
        let table = TriMesh::cuboid([0.9, 0.9, 0.025]).map_err(mesh_err)?;
        let p = &cfg.palette;
        let colours = Colours {
            table: p.resolve(&p.table, "palette.table")?,
            background: p.resolve(&p.background, "palette.background")?,
            robot: p.resolve(&p.robot, "palette.robot")?,
            fingers: p.resolve(&p.fingers, "palette.fingers")?,
        };
        let n = cfg.width * cfg.height;
        Ok(Self {
            width: cfg.width,
            height: cfg.height,
            raster: Rasterizer::new(),
            links,
            palm: g.palm,
            fingers: g.fingers,
            table,
            table_pose: Isometry3::translation(0.45, 0.0, -0.025),
            objects: Vec::new(),
            colours,
            rgb: [vec![0; 3 * n], vec![0; 3 * n]],
            seg: [vec![0; n], vec![0; n]],
        })
    }

    /// Rebuilds object meshes whose shape changed.
    fn sync_objects(&mut self, objects: &[Object]) -> Result<(), SimError> {
        if self.objects.len() != objects.len() {
            self.objects.clear();
        }
        for (i, o) in objects.iter().enumerate() {
            if i < self.objects.len() {
                if self.objects[i].0 != o.shape {
                    self.objects[i] = (o.shape, object_mesh(&o.shape)?);
                }
            } else {
                self.objects.push((o.shape, object_mesh(&o.shape)?));
            }
        }
        Ok(())
    }

    pub fn render(
        &mut self,
        cfg: &EnvConfig,
        gripper: &GripperModel,
        scene: &SceneRef<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(View, View), SimError> {
        self.sync_objects(scene.objects)?;
        let c = self.colours;
        let look = scene.look;
        let light = Lighting {
            ambient: look.ambient as f32,
            direction: Vector3::from(look.light_dir).cast::<f32>(),
            diffuse: look.light_intensity as f32,
        };
        let mut items: Vec<DrawItem<'_>> = Vec::with_capacity(16 + scene.objects.len());
        items.push(DrawItem {
            mesh: &self.table,
            pose: self.table_pose,
            color: c.table,
            id: TABLE_ID,
        });
        for (i, m) in self.links.iter().enumerate() {
            items.push(DrawItem {
                mesh: m,
                pose: scene.links[i].cast::<f32>(),
                color: c.robot,
                id: LINK_ID_BASE + i as u16,
            });
        }
        items.push(DrawItem {
            mesh: &self.palm,
            pose: gripper.base(&scene.flange).cast::<f32>(),
            color: c.fingers,
            id: HAND_ID,
        });
        let pads = gripper.finger_poses(&scene.flange, scene.opening);
        for (k, id) in [LEFT_FINGER_ID, RIGHT_FINGER_ID].into_iter().enumerate() {
            items.push(DrawItem {
                mesh: &self.fingers[k],
                pose: pads[k].cast::<f32>(),
                color: c.fingers,
                id,
            });
        }
        for (o, (_, mesh)) in scene.objects.iter().zip(&self.objects) {
            let pose = Isometry3::from_parts(
                Translation3::new(o.pos[0], o.pos[1], o.pos[2]),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), o.yaw),
            );
            items.push(DrawItem {
                mesh,
                pose: pose.cast::<f32>(),
                color: o.colour,
                id: o.seg_id,
            });
        }
        let base_cam = camera(
            &cfg.cameras.base,
            &Isometry3::identity(),
            look.base_eye,
            look.base_look_at,
            cfg,
        );
        let tcp = gripper.tcp(&scene.flange);
        let w = &cfg.cameras.wrist;
        let wrist_cam = camera(w, &tcp, w.eye, w.look_at, cfg);
        let mut out = [View::default(), View::default()];
        for (k, cam) in [base_cam, wrist_cam].into_iter().enumerate() {
            let cam = cam.ok_or_else(|| {
                SimError::config("cameras", "camera pose became degenerate (look_at jitter?)")
            })?;
            self.raster
                .render(
                    &cam,
                    &light,
                    &items,
                    c.background,
                    crate::scene::BACKGROUND_ID,
                    &mut self.rgb[k],
                    &mut self.seg[k],
                )
                .map_err(|e| SimError::Assets(format!("render: {e}")))?;
            if look.pixel_noise > 0.0 {
                let a = look.pixel_noise;
                for v in self.rgb[k].iter_mut() {
                    let n = rng.random_range(-a..=a);
                    *v = (f64::from(*v) + n).round().clamp(0.0, 255.0) as u8;
                }
            }
            out[k] = View {
                width: self.width,
                height: self.height,
                rgb: self.rgb[k].clone(),
                seg: self.seg[k].clone(),
            };
        }
        let [base, wrist] = out;
        Ok((base, wrist))
    }
}
