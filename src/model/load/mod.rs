//! Where a model comes from and where it runs: LeRobot policy directories, the shipped
//! demo policy, the device and the compute dtype.

pub mod demo;
pub mod device;
pub mod lerobot;
pub mod precision;
