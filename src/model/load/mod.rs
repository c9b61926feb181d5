//! Where a model comes from and where it runs: LeRobot policy directories, the shipped
//! demo policy, checkpoint files, the memory seeded weights may take, the device and the
//! compute dtype.

pub mod checkpoint;
pub mod demo;
pub mod device;
pub mod lerobot;
pub mod memory;
pub mod precision;
pub mod suggest;
