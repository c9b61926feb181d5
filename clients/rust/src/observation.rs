//! Building an observation from camera buffers, state and an instruction.

use crate::{pb, ClientError};

/// One camera image.
#[derive(Debug, Clone)]
pub struct Image {
    inner: pb::Image,
}

impl Image {
    /// Raw RGB8 bytes in HWC order (`height * width * 3`). The server checks the length.
    pub fn rgb8(height: u32, width: u32, data: &[u8]) -> Image {
        Image {
            inner: pb::Image {
                height,
                width,
                encoding: pb::ImageEncoding::Rgb8 as i32,
                data: data.to_vec(),
            },
        }
    }

    /// An HWC RGB8 buffer encoded as JPEG at `quality` (1–100): a tenth of the bytes on the
    /// wire, at the cost of encoding here and decoding on the server.
    pub fn jpeg_from_rgb8(
        height: u32,
        width: u32,
        data: &[u8],
        quality: u8,
    ) -> Result<Image, ClientError> {
        let expected = height as usize * width as usize * 3;
        if data.len() != expected {
            return Err(ClientError::Input(format!(
                "a {height}x{width} RGB8 image needs {expected} bytes, got {}",
                data.len()
            )));
        }
        let mut out = Vec::new();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
        enc.encode(data, width, height, image::ExtendedColorType::Rgb8)
            .map_err(|e| ClientError::Input(format!("JPEG encoding failed: {e}")))?;
        Ok(Image::encoded(pb::ImageEncoding::Jpeg, out))
    }

    /// Already-encoded JPEG bytes (the server reads the size from them).
    pub fn jpeg(bytes: Vec<u8>) -> Image {
        Image::encoded(pb::ImageEncoding::Jpeg, bytes)
    }

    /// Already-encoded PNG bytes.
    pub fn png(bytes: Vec<u8>) -> Image {
        Image::encoded(pb::ImageEncoding::Png, bytes)
    }

    fn encoded(encoding: pb::ImageEncoding, data: Vec<u8>) -> Image {
        Image {
            inner: pb::Image {
                height: 0,
                width: 0,
                encoding: encoding as i32,
                data,
            },
        }
    }

    /// Bytes this image puts on the wire.
    pub fn wire_bytes(&self) -> usize {
        self.inner.data.len()
    }
}

/// A sampler override for one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampler {
    /// The server's fitted two-step sampler.
    TwoStep,
    /// Euler integration with this many steps (1–100).
    Euler(u32),
    /// This many Euler steps (1–4) from the session's last chunk, shifted by
    /// [`Observation::executed`] (the server's `--warm-executed` when unset).
    Warm(u32),
}

impl std::str::FromStr for Sampler {
    type Err = String;
    /// `two-step`, `euler` (10 steps), `euler-N` or `warm-N`.
    fn from_str(s: &str) -> Result<Self, String> {
        let count = |prefix: &str| s.strip_prefix(prefix).and_then(|n| n.parse().ok());
        match s {
            "two-step" => Ok(Sampler::TwoStep),
            "euler" => Ok(Sampler::Euler(10)),
            _ => count("euler-")
                .map(Sampler::Euler)
                .or_else(|| count("warm-").map(Sampler::Warm))
                .ok_or_else(|| {
                    format!("unknown sampler `{s}` (two-step, euler, euler-N or warm-N)")
                }),
        }
    }
}

/// Images by the model's camera names, the robot state and the instruction.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    pub(crate) inner: pb::Observation,
    pub(crate) sampler: Option<Sampler>,
    pub(crate) seed: Option<u64>,
    pub(crate) reuse: Option<pb::ReuseOverride>,
    pub(crate) llm_reuse: Option<bool>,
    pub(crate) rtc: Option<pb::RtcRequest>,
    pub(crate) noise: Vec<f32>,
    pub(crate) executed: Option<u32>,
}

impl Observation {
    pub fn new(prompt: impl Into<String>) -> Observation {
        Observation {
            inner: pb::Observation {
                prompt: prompt.into(),
                ..Default::default()
            },
            ..Default::default()
        }
    }

    /// Adds (or replaces) the image of `camera`.
    pub fn image(mut self, camera: impl Into<String>, image: Image) -> Observation {
        self.inner.images.insert(camera.into(), image.inner);
        self
    }

    pub fn state(mut self, state: &[f32]) -> Observation {
        self.inner.state = state.to_vec();
        self
    }

    pub fn sampler(mut self, sampler: Sampler) -> Observation {
        self.sampler = Some(sampler);
        self
    }

    /// Seeds the flow-matching noise, for reproducible actions.
    pub fn seed(mut self, seed: u64) -> Observation {
        self.seed = Some(seed);
        self
    }

    /// The flow-matching sampler's initial noise x_1 itself, row-major
    /// `[action_horizon, model action dim]` (`Metadata::noise_shape`: the model's padded
    /// action dim, which may be over the robot's `action_dim`), as LeRobot's
    /// `predict_action_chunk(batch, noise=...)` takes it without its batch axis: the same
    /// noise gives the same chunk, here and there. It wins over [`Observation::seed`]; the
    /// server refuses another length, or a value that is not finite (INVALID_ARGUMENT
    /// naming `noise`). An empty slice sends none.
    pub fn noise(mut self, noise: &[f32]) -> Observation {
        self.noise = noise.to_vec();
        self
    }

    /// Turns temporal token reuse off for this request (every vision token recomputed).
    pub fn no_reuse(mut self) -> Observation {
        self.reuse = Some(pb::ReuseOverride {
            enabled: false,
            rho: None,
        });
        self
    }

    /// Reuse with this fraction of tokens recomputed, in (0, 1].
    pub fn reuse_rho(mut self, rho: f32) -> Observation {
        self.reuse = Some(pb::ReuseOverride {
            enabled: true,
            rho: Some(rho),
        });
        self
    }

    /// Prefix-LLM token reuse on or off for this request (the server's setting otherwise).
    pub fn llm_reuse(mut self, on: bool) -> Observation {
        self.llm_reuse = Some(on);
        self
    }

    /// Real-time chunking for this request: the server pulls the new chunk toward the
    /// session's last one (see `RtcRequest` in the proto for the fields).
    pub fn rtc(mut self, rtc: pb::RtcRequest) -> Observation {
        self.rtc = Some(rtc);
        self
    }

    /// Actions of the session's last chunk the robot had executed when it took this
    /// observation: what [`Sampler::Warm`] shifts that chunk by.
    pub fn executed(mut self, executed: u32) -> Observation {
        self.executed = Some(executed);
        self
    }

    /// Bytes of image data this observation carries.
    pub fn wire_bytes(&self) -> usize {
        self.inner.images.values().map(|i| i.data.len()).sum()
    }

    pub(crate) fn request(&self, session_id: &str) -> pb::ActRequest {
        use pb::sampler_override::Kind;
        pb::ActRequest {
            session_id: session_id.to_string(),
            observation: Some(self.inner.clone()),
            sampler: self.sampler.map(|s| pb::SamplerOverride {
                kind: Some(match s {
                    Sampler::TwoStep => Kind::TwoStep(true),
                    Sampler::Euler(n) => Kind::EulerSteps(n),
                    Sampler::Warm(n) => Kind::WarmSteps(n),
                }),
            }),
            seed: self.seed,
            reuse: self.reuse,
            llm_reuse: self.llm_reuse,
            rtc: self.rtc,
            noise: self.noise.clone(),
            executed: self.executed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jpeg_encoding_checks_the_buffer_and_shrinks_it() {
        let frame: Vec<u8> = (0..64 * 48 * 3).map(|i| (i / 3 % 64) as u8).collect();
        let jpeg = Image::jpeg_from_rgb8(48, 64, &frame, 90).unwrap();
        assert!(jpeg.wire_bytes() < frame.len());
        assert_eq!(jpeg.inner.encoding, pb::ImageEncoding::Jpeg as i32);
        assert!(Image::jpeg_from_rgb8(48, 64, &frame[1..], 90).is_err());
        let req = Observation::new("go")
            .image("base_0_rgb", jpeg)
            .state(&[1.0])
            .sampler(Sampler::Euler(4))
            .seed(3)
            .request("s");
        assert_eq!(req.session_id, "s");
        assert_eq!(req.seed, Some(3));
        assert_eq!(
            req.sampler.unwrap().kind,
            Some(pb::sampler_override::Kind::EulerSteps(4))
        );
        assert_eq!("euler-7".parse::<Sampler>(), Ok(Sampler::Euler(7)));
        assert_eq!("warm-1".parse::<Sampler>(), Ok(Sampler::Warm(1)));
        assert!("rk4".parse::<Sampler>().is_err());
    }
}
