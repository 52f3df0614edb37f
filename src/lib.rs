//! DOCIR: disentangled object-centric image representations for robot manipulation.
//!
//! This umbrella crate re-exports the member crates so an application can depend on one
//! crate; each member is usable on its own too.

pub use docir_mask as mask;
pub use docir_policy as policy;
pub use docir_robot as robot;
pub use docir_segment as segment;
pub use docir_sim as sim;

pub mod deploy;
pub mod grid;
pub mod record;
pub mod video;

#[cfg(all(feature = "franka", feature = "robotiq"))]
pub mod hardware;
