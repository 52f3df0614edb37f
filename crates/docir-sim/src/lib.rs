#![cfg_attr(not(feature = "std"), no_std)]
#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

// --- no_std core: kinematics and the gripper model ---
pub mod gripper;
pub mod kinematics;

// --- std: meshes, URDF, rendering ---
#[cfg(feature = "std")]
pub mod mesh;
#[cfg(feature = "std")]
pub mod render;
#[cfg(feature = "std")]
pub mod urdf;

pub use gripper::{GripperKind, GripperModel};
pub use kinematics::{IkParams, IkSolution, JointLimits, KinematicsError, PandaKinematics};
#[cfg(feature = "std")]
pub use mesh::{MeshError, TriMesh};
#[cfg(feature = "std")]
pub use render::{DrawItem, Lighting, PinholeCamera, Rasterizer, RenderError};

// --- std: scenes, contact, tasks, the environment and its state ---
#[cfg(feature = "std")]
pub mod api;
#[cfg(feature = "std")]
pub mod config;
#[cfg(feature = "std")]
pub mod contact;
#[cfg(feature = "std")]
pub mod env;
#[cfg(feature = "std")]
pub mod error;
#[cfg(feature = "std")]
pub mod expert;
#[cfg(feature = "std")]
pub mod scene;
#[cfg(feature = "std")]
pub mod setup;
#[cfg(feature = "std")]
pub mod state;
#[cfg(feature = "std")]
pub mod state_bank;
#[cfg(feature = "std")]
pub mod task;
#[cfg(feature = "std")]
pub mod vec_env;
#[cfg(feature = "video")]
pub mod video;

#[cfg(feature = "std")]
pub use config::{EnvConfig, GripperPreset, OodMode, TargetMode, TaskKind};
#[cfg(feature = "std")]
pub use env::{
    Action, Env, GroundTruth, Observation, Proprio, SimEnv, SimState, Step, StepInfo, View,
};
#[cfg(feature = "std")]
pub use error::SimError;
#[cfg(feature = "std")]
pub use expert::Expert;
#[cfg(feature = "std")]
pub use setup::RobotSetup;
#[cfg(feature = "std")]
pub use state_bank::StateBank;
#[cfg(feature = "std")]
pub use vec_env::VecEnv;
