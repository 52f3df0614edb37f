//! The real robot behind the deployment loop: a Franka arm through `franka-rs`, a Robotiq 2F
//! gripper over Modbus RTU (TCP tunnel or serial), and two cameras (V4L2 devices with the
//! `v4l` feature, or folders of PNGs to replay), resized to the policy's frames.
//!
//! Built with the `franka` and `robotiq` features (`--features hardware`); `docir-robot`
//! holds the drivers, this module only opens them from command-line style specs.

use std::net::TcpStream;
use std::path::Path;

use docir_robot::camera::{CameraError, ImageSequenceCamera, ResizeError, ResizedCamera};
use docir_robot::franka::{FrankaArm, FrankaArmError, FrankaConfig, FrankaLoop};
use docir_robot::robotiq::{Robotiq2F, RobotiqConfig, RobotiqError, SerialRtu};
use docir_robot::{Camera, ErrorType, FrameInfo, Gripper, GripperCommand, GripperState};

/// What can go wrong opening the hardware.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HardwareError {
    /// A `--gripper` value that is neither `tcp:HOST:PORT` nor `serial:DEVICE`.
    #[error("gripper `{0}`: expected tcp:HOST:PORT or serial:DEVICE")]
    GripperSpec(String),
    /// The gripper could not be reached.
    #[error("gripper `{spec}`: {source}")]
    Gripper {
        /// The spec as given.
        spec: String,
        /// The driver's error.
        source: RobotiqError,
    },
    /// The arm could not be reached or its control loop not started.
    #[error("arm at {address}: {source}")]
    Arm {
        /// The FCI address.
        address: String,
        /// The driver's error.
        source: FrankaArmError,
    },
    /// A camera could not be opened.
    #[error("camera `{spec}`: {message}")]
    Camera {
        /// The spec as given.
        spec: String,
        /// What failed.
        message: String,
    },
}

/// Where the gripper is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GripperSpec {
    /// A TCP endpoint carrying raw RTU frames, `HOST:PORT`.
    Tcp(String),
    /// A serial device, e.g. `/dev/ttyUSB0`.
    Serial(String),
}

impl core::str::FromStr for GripperSpec {
    type Err = HardwareError;

    fn from_str(s: &str) -> Result<Self, HardwareError> {
        let bad = || HardwareError::GripperSpec(s.to_string());
        match s.split_once(':') {
            Some(("tcp", rest)) => {
                let (host, port) = rest.rsplit_once(':').ok_or_else(bad)?;
                if host.is_empty() || port.parse::<u16>().is_err() {
                    return Err(bad());
                }
                Ok(GripperSpec::Tcp(rest.to_string()))
            }
            Some(("serial", dev)) if !dev.is_empty() => Ok(GripperSpec::Serial(dev.to_string())),
            _ => Err(bad()),
        }
    }
}

/// A Robotiq 2F on either transport.
#[derive(Debug)]
pub enum HwGripper {
    /// Over TCP.
    Tcp(Robotiq2F<TcpStream>),
    /// Over a serial port.
    Serial(Robotiq2F<SerialRtu>),
}

impl HwGripper {
    /// Opens the gripper at `spec` (`tcp:HOST:PORT` or `serial:DEVICE`). Nothing moves: call
    /// [`Gripper::activate`] (the fingers sweep) before the first command.
    ///
    /// # Errors
    /// [`HardwareError::GripperSpec`] for a malformed spec, [`HardwareError::Gripper`] when
    /// the port cannot be opened.
    pub fn open(spec: &str, cfg: RobotiqConfig) -> Result<Self, HardwareError> {
        let wrap = |source| HardwareError::Gripper {
            spec: spec.to_string(),
            source,
        };
        Ok(match spec.parse::<GripperSpec>()? {
            GripperSpec::Tcp(addr) => {
                HwGripper::Tcp(Robotiq2F::connect_tcp(&addr, cfg).map_err(wrap)?)
            }
            GripperSpec::Serial(dev) => {
                HwGripper::Serial(Robotiq2F::open_serial(&dev, cfg).map_err(wrap)?)
            }
        })
    }
}

impl ErrorType for HwGripper {
    type Error = RobotiqError;
}

impl Gripper for HwGripper {
    fn activate(&mut self) -> Result<(), RobotiqError> {
        match self {
            HwGripper::Tcp(g) => g.activate(),
            HwGripper::Serial(g) => g.activate(),
        }
    }

    fn command(&mut self, cmd: &GripperCommand) -> Result<(), RobotiqError> {
        match self {
            HwGripper::Tcp(g) => g.command(cmd),
            HwGripper::Serial(g) => g.command(cmd),
        }
    }

    fn state(&mut self) -> Result<GripperState, RobotiqError> {
        match self {
            HwGripper::Tcp(g) => g.state(),
            HwGripper::Serial(g) => g.state(),
        }
    }
}

/// A camera device or a folder of frames to replay.
#[derive(Debug)]
pub enum CameraSource {
    /// A folder of PNGs, replayed in a loop at 20 fps (rehearsals, `--dry-run` checks).
    Sequence(ImageSequenceCamera),
    /// A V4L2 device at 640×480.
    #[cfg(feature = "v4l")]
    V4l(docir_robot::camera::V4lCamera),
    /// A network camera: a snapshot per GET, with its capture time.
    #[cfg(feature = "http")]
    Http(docir_robot::http_camera::HttpCamera),
}

impl ErrorType for CameraSource {
    type Error = CameraError;
}

impl Camera for CameraSource {
    fn resolution(&mut self) -> Result<(u32, u32), CameraError> {
        match self {
            CameraSource::Sequence(c) => c.resolution(),
            #[cfg(feature = "v4l")]
            CameraSource::V4l(c) => c.resolution(),
            #[cfg(feature = "http")]
            CameraSource::Http(c) => c.resolution(),
        }
    }

    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, CameraError> {
        match self {
            CameraSource::Sequence(c) => c.capture_into(rgb),
            #[cfg(feature = "v4l")]
            CameraSource::V4l(c) => c.capture_into(rgb),
            #[cfg(feature = "http")]
            CameraSource::Http(c) => c.capture_into(rgb),
        }
    }
}

/// A camera delivering the policy's frame size.
pub type HwCamera = ResizedCamera<CameraSource>;

/// Opens `spec` (a folder of PNGs, or a V4L2 device such as `/dev/video4` with the `v4l`
/// feature) and resizes its frames to `width × height` (centred crop, area averaging).
///
/// # Errors
/// [`HardwareError::Camera`] naming the spec: it cannot be opened, this build has no V4L2
/// support, or its frames are smaller than the policy's.
pub fn open_camera(spec: &str, width: u32, height: u32) -> Result<HwCamera, HardwareError> {
    let err = |message: String| HardwareError::Camera {
        spec: spec.to_string(),
        message,
    };
    let source = open_camera_native(spec)?;
    ResizedCamera::new(source, width, height)
        .map_err(|e: ResizeError<CameraError>| err(e.to_string()))
}

/// Opens `spec` as [`open_camera`] does, at the camera's own resolution (data collection
/// for annotation keeps every pixel).
///
/// # Errors
/// [`HardwareError::Camera`] naming the spec.
pub fn open_camera_native(spec: &str) -> Result<CameraSource, HardwareError> {
    let err = |message: String| HardwareError::Camera {
        spec: spec.to_string(),
        message,
    };
    if spec.starts_with("http://") {
        return open_http(spec).map_err(err);
    }
    if Path::new(spec).is_dir() {
        Ok(CameraSource::Sequence(
            ImageSequenceCamera::open(spec, 20.0, true).map_err(|e| err(e.to_string()))?,
        ))
    } else {
        open_device(spec).map_err(err)
    }
}

#[cfg(feature = "http")]
fn open_http(spec: &str) -> Result<CameraSource, String> {
    use docir_robot::http_camera::{HttpCamera, HttpCameraConfig};
    HttpCamera::connect(spec, HttpCameraConfig::default())
        .map(CameraSource::Http)
        .map_err(|e| e.to_string())
}

#[cfg(not(feature = "http"))]
fn open_http(_spec: &str) -> Result<CameraSource, String> {
    Err("this build has no network cameras (rebuild with `--features http`)".to_string())
}

#[cfg(feature = "v4l")]
fn open_device(spec: &str) -> Result<CameraSource, String> {
    docir_robot::camera::V4lCamera::open(spec, 640, 480, 30)
        .map(CameraSource::V4l)
        .map_err(|e| e.to_string())
}

#[cfg(not(feature = "v4l"))]
fn open_device(_spec: &str) -> Result<CameraSource, String> {
    Err(
        "not a folder, and this build has no V4L2 support (rebuild with `--features v4l`; it \
         needs libclang)"
            .to_string(),
    )
}

/// Connects to the Franka control box at `address` and starts Cartesian target control at
/// the current pose (nothing moves until a command arrives).
///
/// # Errors
/// [`HardwareError::Arm`] with the driver's reason.
pub fn connect_arm(
    address: &str,
    cfg: FrankaConfig,
) -> Result<FrankaArm<FrankaLoop>, HardwareError> {
    FrankaArm::connect(address, cfg).map_err(|source| HardwareError::Arm {
        address: address.to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gripper_specs_parse_or_say_what_is_expected() {
        assert_eq!(
            "tcp:192.168.1.11:63352".parse::<GripperSpec>().unwrap(),
            GripperSpec::Tcp("192.168.1.11:63352".into())
        );
        assert_eq!(
            "serial:/dev/ttyUSB0".parse::<GripperSpec>().unwrap(),
            GripperSpec::Serial("/dev/ttyUSB0".into())
        );
        for bad in [
            "",
            "tcp:host",
            "tcp::80",
            "tcp:host:port",
            "serial:",
            "usb:/dev/x",
            "/dev/ttyUSB0",
        ] {
            let e = bad.parse::<GripperSpec>().unwrap_err();
            assert!(e.to_string().contains("tcp:HOST:PORT"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_gripper_port_that_is_not_there_is_a_named_error() {
        let e = HwGripper::open("serial:/dev/docir-no-such-port", RobotiqConfig::default())
            .unwrap_err();
        assert!(e.to_string().contains("/dev/docir-no-such-port"), "{e}");
        // A TCP endpoint that accepts the connection opens without moving anything.
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let g = HwGripper::open(&format!("tcp:{addr}"), RobotiqConfig::default()).unwrap();
        assert!(matches!(g, HwGripper::Tcp(_)));
    }

    #[test]
    fn cameras_open_from_folders_at_the_policy_size() {
        let d = std::env::temp_dir().join(format!("docir-hw-cam-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        image::RgbImage::from_pixel(128, 96, image::Rgb([10, 20, 30]))
            .save(d.join("0.png"))
            .unwrap();
        let spec = d.to_string_lossy().to_string();
        let mut cam = open_camera(&spec, 64, 64).unwrap();
        let f = cam.capture().unwrap();
        assert_eq!((f.info.width, f.info.height), (64, 64));
        assert_eq!(&f.rgb[..3], &[10, 20, 30]);
        let e = open_camera(&spec, 256, 256).unwrap_err();
        assert!(e.to_string().contains(&spec), "{e}");
        let e = open_camera("/dev/docir-no-such-camera", 64, 64).unwrap_err();
        assert!(e.to_string().contains("/dev/docir-no-such-camera"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
