//! Where a layer's tensors come from, under the names a checkpoint gives them.
//!
//! Each layer declares its tensors once, through a [`Scope`] (a name prefix over a
//! [`Source`], as candle-nn's `VarBuilder::pp` scopes names), into a struct generic over
//! the tensor type. Over [`Weights`] a declaration takes every tensor, checked and in the
//! dtype the layer keeps it in; over [`Specs`] the same declaration lists the names,
//! shapes and seeded initialisation, which the seeded weights, the checks before a build
//! and the LeRobot loader's choice of tensors all follow. So a name is written in one
//! place, and the list can never disagree with what the layers read.

use candle_core::{DType, Tensor};

use crate::model::error::Result;
use crate::model::weights::{Init, TensorSpec, Weights};

/// Something a layer's declaration can take its tensors from.
pub trait Source {
    /// What a declared tensor becomes: a checkpoint tensor, or nothing (a listing).
    type Tensor;
    /// The tensor `name` of `shape`, in `dtype`; `init` is how seeded weights fill it.
    fn tensor(
        &mut self,
        name: String,
        shape: &[usize],
        init: Init,
        dtype: DType,
    ) -> Result<Self::Tensor>;
}

impl Source for Weights {
    type Tensor = Tensor;
    fn tensor(&mut self, name: String, shape: &[usize], _: Init, dtype: DType) -> Result<Tensor> {
        self.take_as(&name, shape, dtype)
    }
}

/// A listing of every tensor declared through it, in declaration order.
#[derive(Debug, Default)]
pub struct Specs(pub Vec<TensorSpec>);

impl Source for Specs {
    type Tensor = ();
    fn tensor(&mut self, name: String, shape: &[usize], init: Init, _: DType) -> Result<()> {
        self.0.push(TensorSpec {
            name,
            shape: shape.to_vec(),
            init,
        });
        Ok(())
    }
}

/// A dense layer's weight [out, in] and bias [out], as stored.
pub struct LinearTensors<T> {
    pub weight: T,
    pub bias: T,
}

/// A name prefix over a source: `scope.pp("layers.0").linear("mlp.fc1", …)` declares
/// `<prefix>layers.0.mlp.fc1.weight` and `.bias`.
pub struct Scope<'s, S: Source> {
    source: &'s mut S,
    prefix: String,
}

impl<'s, S: Source> Scope<'s, S> {
    /// The root scope: names as written.
    pub fn root(source: &'s mut S) -> Scope<'s, S> {
        Scope {
            source,
            prefix: String::new(),
        }
    }

    /// A scope under `prefix`, written with its trailing `.` (the checkpoint's prefixes
    /// are constants that end in one).
    pub fn under(&mut self, prefix: &str) -> Scope<'_, S> {
        Scope {
            prefix: format!("{}{prefix}", self.prefix),
            source: &mut *self.source,
        }
    }

    /// A scope one name deeper: `pp("layers.3")` prefixes `layers.3.`.
    pub fn pp(&mut self, name: impl std::fmt::Display) -> Scope<'_, S> {
        Scope {
            prefix: format!("{}{name}.", self.prefix),
            source: &mut *self.source,
        }
    }

    /// One tensor under this scope.
    pub fn tensor(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        dtype: DType,
    ) -> Result<S::Tensor> {
        let name = format!("{}{name}", self.prefix);
        self.source.tensor(name, shape, init, dtype)
    }

    /// `name.weight` [out, inp], seeded at unit activation scale.
    pub fn weight(
        &mut self,
        name: &str,
        out: usize,
        inp: usize,
        dtype: DType,
    ) -> Result<S::Tensor> {
        let fan_in = Init::Linear { fan_in: inp };
        self.pp(name).tensor("weight", &[out, inp], fan_in, dtype)
    }

    /// `name.weight` [out, inp] and `name.bias` [out].
    pub fn linear(
        &mut self,
        name: &str,
        out: usize,
        inp: usize,
        dtype: DType,
    ) -> Result<LinearTensors<S::Tensor>> {
        Ok(LinearTensors {
            weight: self.weight(name, out, inp, dtype)?,
            bias: self.pp(name).tensor("bias", &[out], Init::Small, dtype)?,
        })
    }

    /// A LayerNorm's scale (seeded near one) and shift, [width] each, in f32.
    pub fn layer_norm(&mut self, name: &str, width: usize) -> Result<(S::Tensor, S::Tensor)> {
        let mut s = self.pp(name);
        Ok((
            s.tensor("weight", &[width], Init::NearOne, DType::F32)?,
            s.tensor("bias", &[width], Init::Small, DType::F32)?,
        ))
    }
}
