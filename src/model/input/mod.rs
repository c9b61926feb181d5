//! What a request becomes before the network sees it: camera frames resized and cut into
//! patches, the prompt tokenized, the robot's state normalised and padded (and the
//! action chunk mapped back to the robot's units on the way out).

pub mod conventions;
pub mod image;
pub mod preprocess;
pub mod prompt_digest;
pub mod resize;
pub mod resize_torch;
pub mod robot_io;
pub mod tokenizer;
