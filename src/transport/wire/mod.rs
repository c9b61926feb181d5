//! The wire vocabulary: the name a client, a dashboard or a report reads for each model
//! and engine value (a chunk's kind, why it ran in full, a reuse mode, an RTC source, …).
//!
//! The model's and the engine's enums carry no strings. Each has a mirror here whose
//! names strum derives once from the variant names (the `&'static str`, the parser and the
//! aliases a parser also accepts), and clap's flags and Prometheus' labels read those same
//! names. The `From` pair each mirror gets is the one place a model value meets its name,
//! so a renamed variant that forgets its wire name does not compile.

mod sampler;
#[cfg(test)]
mod tests;

pub use sampler::{parse_sampler, sampler_json, sampler_name};

use crate::engine::EvictionReason as EngineEviction;
use crate::model::config::Variant as ModelVariant;
use crate::model::reuse::DriftMetric as ModelDriftMetric;
use crate::model::sampling::rtc::{
    ColdReason as ModelColdReason, GuidanceMode as ModelGuidanceMode, RtcStatus as ModelRtcStatus,
    Source as ModelRtcSource,
};
use crate::model::{
    ChunkKind as ModelChunkKind, FullReason as ModelFullReason, ReuseMode as ModelReuseMode,
};

/// A model or engine value's name on the wire, through its mirror in this module.
pub trait WireName: Copy {
    fn wire_name(self) -> &'static str;
}

/// Declares a wire mirror of a model enum (same variants, in the same order), its
/// conversions both ways, its name, and its clap value (aliases included).
macro_rules! mirror {
    ($(#[$meta:meta])* $wire:ident <=> $model:ident { $($(#[$vmeta:meta])* $variant:ident),+ $(,)? }) => {
        #[derive(
            Debug, Clone, Copy, PartialEq, Eq, strum::IntoStaticStr, strum::EnumString,
            strum::VariantArray, strum::EnumMessage,
        )]
        $(#[$meta])*
        pub enum $wire {
            $($(#[$vmeta])* $variant),+
        }

        impl From<$model> for $wire {
            fn from(m: $model) -> Self {
                match m {
                    $($model::$variant => $wire::$variant),+
                }
            }
        }

        impl From<$wire> for $model {
            fn from(w: $wire) -> Self {
                match w {
                    $($wire::$variant => $model::$variant),+
                }
            }
        }

        impl $wire {
            pub fn as_str(self) -> &'static str {
                self.into()
            }
        }

        impl WireName for $model {
            fn wire_name(self) -> &'static str {
                $wire::from(self).as_str()
            }
        }

        impl clap::ValueEnum for $wire {
            fn value_variants<'a>() -> &'a [Self] {
                <Self as strum::VariantArray>::VARIANTS
            }
            fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
                let name = self.as_str();
                let aliases = strum::EnumMessage::get_serializations(self)
                    .iter()
                    .filter(|s| **s != name);
                Some(clap::builder::PossibleValue::new(name).aliases(aliases.copied()))
            }
        }
    };
}

mirror! {
    /// What a chunk was: `full` (the whole ViT ran) or `reuse`.
    #[strum(serialize_all = "lowercase")]
    ChunkKind <=> ModelChunkKind { Full, Reuse }
}

mirror! {
    /// Why a chunk ran the whole ViT: the `reason` label and the replies' `full_reason`.
    #[strum(serialize_all = "snake_case")]
    FullReason <=> ModelFullReason {
        Cold,
        Periodic,
        PromptChanged,
        CamerasChanged,
        ImageSizeChanged,
        ModeChanged,
        ReuseDisabled,
        Drift,
    }
}

mirror! {
    /// What a reused ViT token inherits. `full` is the name `layer` had before; it is
    /// still read.
    #[strum(serialize_all = "lowercase")]
    ReuseMode <=> ModelReuseMode {
        Attention,
        #[strum(to_string = "layer", serialize = "full")]
        Layer,
    }
}

mirror! {
    /// What the drift rule measures.
    #[strum(serialize_all = "kebab-case")]
    DriftMetric <=> ModelDriftMetric { KeyCosine, ChangedFraction }
}

mirror! {
    /// The architecture: `pi0`, `pi05` or `smolvla`.
    #[strum(serialize_all = "lowercase")]
    Variant <=> ModelVariant { Pi0, Pi05, SmolVla }
}

mirror! {
    /// How RTC guidance is computed (`--rtc-guidance`).
    #[strum(serialize_all = "snake_case")]
    GuidanceMode <=> ModelGuidanceMode { Constant, Vjp }
}

mirror! {
    /// What RTC did for a chunk: the `status` label and the replies' `rtc.status`.
    #[strum(serialize_all = "snake_case")]
    RtcStatus <=> ModelRtcStatus { Guided, Measured, Cold }
}

mirror! {
    /// Where an RTC count came from: the `source` label.
    #[strum(serialize_all = "snake_case")]
    RtcSource <=> ModelRtcSource { Request, Estimated, Clamped }
}

mirror! {
    /// Why an RTC chunk was cold.
    #[strum(serialize_all = "snake_case")]
    ColdReason <=> ModelColdReason { NoCommittedChunk, PromptChanged, CommittedChunkExhausted }
}

mirror! {
    /// Why a session was removed: the eviction counter's `reason` label.
    #[strum(serialize_all = "snake_case")]
    EvictionReason <=> EngineEviction { Ttl, Capacity, Closed }
}

/// A clap value parser that reads a wire name (aliases included) into the model value it
/// names, so a flag shows and accepts exactly the names the wire uses.
pub fn flag<W, M>() -> impl clap::builder::TypedValueParser<Value = M>
where
    W: clap::ValueEnum + Clone + Send + Sync + 'static,
    M: From<W> + Clone + Send + Sync + 'static,
{
    use clap::builder::TypedValueParser;
    clap::builder::EnumValueParser::<W>::new().map(M::from)
}
