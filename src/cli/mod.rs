//! What the subcommands share on their command lines: the model options and the value
//! parsers for their flags.

pub mod model_args;
pub mod values;
