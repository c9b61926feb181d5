//! Conversions every transport shares: compressed and array images to the model's RGB8
//! HWC, and the one helper that builds a field-naming input error.

use crate::engine::clipped;
use crate::engine::EngineError;

/// A field-naming input error. A field's path can quote a client's key, so it is kept
/// short (the message is clipped where it is sent).
pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> EngineError {
    let field = field.into();
    EngineError::InvalidInput {
        field: match clipped(&field, MAX_FIELD) {
            std::borrow::Cow::Borrowed(_) => field,
            c => c.into_owned(),
        },
        message: message.into(),
    }
}

/// The longest field path an error names.
const MAX_FIELD: usize = 256;

/// Largest side of an image the server decodes; bounds memory per request.
pub const MAX_DECODED_SIDE: u32 = 4096;

/// How a client encodes the bytes of one camera image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageEncoding {
    /// Raw `height * width * 3` bytes, row-major HWC.
    Rgb8,
    Jpeg,
    Png,
}

impl ImageEncoding {
    pub fn parse(s: &str, field: &str) -> Result<Self, EngineError> {
        match s.to_ascii_lowercase().as_str() {
            "rgb8" => Ok(Self::Rgb8),
            "jpeg" | "jpg" => Ok(Self::Jpeg),
            "png" => Ok(Self::Png),
            other => Err(invalid(
                field,
                format!("unknown encoding `{other}` (rgb8, jpeg or png)"),
            )),
        }
    }
}

/// One camera image as (height, width, RGB8 HWC bytes). For JPEG / PNG a declared size
/// of 0 takes the image's own; a non-zero one must match it. Raw RGB8 is checked against
/// its declared size by the model, which names the field.
pub fn decode_image(
    encoding: ImageEncoding,
    height: usize,
    width: usize,
    bytes: Vec<u8>,
    field: &str,
) -> Result<(usize, usize, Vec<u8>), EngineError> {
    let format = match encoding {
        ImageEncoding::Rgb8 => return Ok((height, width, bytes)),
        ImageEncoding::Jpeg => image::ImageFormat::Jpeg,
        ImageEncoding::Png => image::ImageFormat::Png,
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_DECODED_SIDE);
    limits.max_image_height = Some(MAX_DECODED_SIDE);
    limits.max_alloc = Some(256 << 20);
    reader.limits(limits);
    let name = format!("{encoding:?}").to_ascii_uppercase();
    let decoded = reader
        .decode()
        .map_err(|e| {
            invalid(
                format!("{field}.data"),
                format!("cannot decode {name}: {e}"),
            )
        })?
        .to_rgb8();
    let (w, h) = (decoded.width() as usize, decoded.height() as usize);
    for (what, declared, actual) in [("height", height, h), ("width", width, w)] {
        if declared != 0 && declared != actual {
            return Err(invalid(
                format!("{field}.{what}"),
                format!("declared {declared}, the image has {actual}"),
            ));
        }
    }
    Ok((h, w, decoded.into_raw()))
}

/// One camera image as a transport received it.
pub struct EncodedImage {
    pub encoding: ImageEncoding,
    /// Declared size; 0 takes a JPEG / PNG's own.
    pub height: usize,
    pub width: usize,
    pub bytes: Vec<u8>,
}

/// A camera image as the model takes it: (camera, height, width, RGB8 HWC bytes).
pub type DecodedImage = (String, usize, usize, Vec<u8>);

/// What is checked before any image of a request is decoded.
pub struct ImageBudget<'a> {
    /// The model camera slot a client's camera name answers to.
    pub camera_slot: &'a dyn Fn(&str) -> Option<usize>,
    /// The model's camera names, for the error refusing any other (called only then).
    pub cameras: &'a dyn Fn() -> Vec<String>,
    /// Decoded RGB8 bytes of all the request's images together, at most.
    pub max_decoded_bytes: usize,
}

/// Every camera of a request, decoded. `unwrap` turns a transport's image (base64
/// JSON, a protobuf message) into an [`EncodedImage`]; it gets the field name
/// (`images.CAMERA`) to put in its errors, as decoding does. Before anything is decoded:
/// every camera must answer to one of the model's (once), every size must be known from
/// the declaration or the JPEG / PNG header and within [`MAX_DECODED_SIDE`], and all of
/// them together must fit `budget.max_decoded_bytes`, so a small body cannot make the
/// server allocate gigabytes.
pub fn decode_images<W>(
    images: impl IntoIterator<Item = (String, W)>,
    budget: &ImageBudget<'_>,
    mut unwrap: impl FnMut(W, &str) -> Result<EncodedImage, EngineError>,
) -> Result<Vec<DecodedImage>, EngineError> {
    let mut slots = Vec::new();
    let mut sized = Vec::new();
    let mut total = 0usize;
    for (camera, wire) in images {
        let field = format!("images.{camera}");
        let slot = (budget.camera_slot)(&camera).ok_or_else(|| {
            let cameras = (budget.cameras)().join(", ");
            invalid(
                field.clone(),
                format!("not one of the model's cameras ({cameras})"),
            )
        })?;
        if slots.contains(&slot) {
            return Err(invalid(field, "the model's camera is given twice"));
        }
        slots.push(slot);
        let img = unwrap(wire, &field)?;
        let (h, w) = image_size(&img, &field)?;
        total = total.saturating_add(h.saturating_mul(w).saturating_mul(3));
        if total > budget.max_decoded_bytes {
            return Err(invalid(
                "images",
                format!(
                    "the images decode to more than the server's {} bytes per request",
                    budget.max_decoded_bytes
                ),
            ));
        }
        sized.push((camera, field, img));
    }
    sized
        .into_iter()
        .map(|(camera, field, img)| {
            let (h, w, data) =
                decode_image(img.encoding, img.height, img.width, img.bytes, &field)?;
            Ok((camera, h, w, data))
        })
        .collect()
}

/// An image's (height, width) without decoding it: the declared size of raw RGB8 (whose
/// byte count must match), the header's for JPEG / PNG (a declared size must match it).
fn image_size(img: &EncodedImage, field: &str) -> Result<(usize, usize), EngineError> {
    let too_large = |what: &str, n: usize| {
        invalid(
            format!("{field}.{what}"),
            format!("{n} is over the largest side the server decodes, {MAX_DECODED_SIDE}"),
        )
    };
    let (h, w) = match img.encoding {
        ImageEncoding::Rgb8 => {
            for (what, n) in [("height", img.height), ("width", img.width)] {
                if n == 0 {
                    return Err(invalid(format!("{field}.{what}"), "must be given for rgb8"));
                }
                if n > MAX_DECODED_SIDE as usize {
                    return Err(too_large(what, n));
                }
            }
            let want = img.height * img.width * 3;
            if img.bytes.len() != want {
                return Err(invalid(
                    format!("{field}.data"),
                    format!(
                        "{} bytes, but {} x {} rgb8 is {want}",
                        img.bytes.len(),
                        img.height,
                        img.width
                    ),
                ));
            }
            (img.height, img.width)
        }
        ImageEncoding::Jpeg | ImageEncoding::Png => {
            let format = match img.encoding {
                ImageEncoding::Jpeg => image::ImageFormat::Jpeg,
                _ => image::ImageFormat::Png,
            };
            let name = format!("{:?}", img.encoding).to_ascii_uppercase();
            let (w, h) = image::ImageReader::with_format(std::io::Cursor::new(&img.bytes), format)
                .into_dimensions()
                .map_err(|e| {
                    invalid(
                        format!("{field}.data"),
                        format!("cannot decode {name}: {e}"),
                    )
                })?;
            let (h, w) = (h as usize, w as usize);
            for (what, declared, actual) in [("height", img.height, h), ("width", img.width, w)] {
                if declared != 0 && declared != actual {
                    return Err(invalid(
                        format!("{field}.{what}"),
                        format!("declared {declared}, the image has {actual}"),
                    ));
                }
                if actual > MAX_DECODED_SIDE as usize {
                    return Err(too_large(what, actual));
                }
            }
            (h, w)
        }
    };
    Ok((h, w))
}

/// Element types of a numpy-style array, by numpy's `dtype.str`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    I32,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// Little-endian (or byte-sized) dtypes only: numpy writes `<` on every common host.
    pub fn parse(s: &str, field: &str) -> Result<Self, EngineError> {
        Ok(match s {
            "|u1" | "<u1" | "u1" | "uint8" => Dtype::U8,
            "<i4" | "int32" => Dtype::I32,
            "<i8" | "int64" => Dtype::I64,
            "<f4" | "float32" => Dtype::F32,
            "<f8" | "float64" => Dtype::F64,
            other => {
                return Err(invalid(
                    format!("{field}.dtype"),
                    format!("unsupported dtype `{other}` (|u1, <i4, <i8, <f4 or <f8)"),
                ))
            }
        })
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::I32 | Dtype::F32 => 4,
            Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

/// A borrowed C-order array whose byte length has been checked against its shape.
#[derive(Debug, Clone, Copy)]
pub struct ArrayView<'a> {
    pub dtype: Dtype,
    pub shape: &'a [usize],
    pub data: &'a [u8],
}

impl<'a> ArrayView<'a> {
    pub fn new(
        dtype: Dtype,
        shape: &'a [usize],
        data: &'a [u8],
        field: &str,
    ) -> Result<Self, EngineError> {
        let expected = shape
            .iter()
            .try_fold(dtype.size(), |n, &d| n.checked_mul(d));
        match expected {
            Some(n) if n == data.len() => Ok(Self { dtype, shape, data }),
            _ => Err(invalid(
                format!("{field}.shape"),
                format!(
                    "shape {shape:?} of {dtype:?} needs {} bytes, the data has {}",
                    expected.map_or("too many".to_string(), |n| n.to_string()),
                    data.len()
                ),
            )),
        }
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Element `i` as f64.
    fn get(&self, i: usize) -> f64 {
        let b = &self.data[i * self.dtype.size()..(i + 1) * self.dtype.size()];
        match self.dtype {
            Dtype::U8 => b[0] as f64,
            Dtype::I32 => i32::from_le_bytes(b.try_into().unwrap()) as f64,
            Dtype::I64 => i64::from_le_bytes(b.try_into().unwrap()) as f64,
            Dtype::F32 => f32::from_le_bytes(b.try_into().unwrap()) as f64,
            Dtype::F64 => f64::from_le_bytes(b.try_into().unwrap()),
        }
    }

    /// Every element as f32, for state vectors (any shape, flattened).
    pub fn to_f32(&self) -> Vec<f32> {
        (0..self.len()).map(|i| self.get(i) as f32).collect()
    }

    /// A camera image as (height, width, RGB8 HWC bytes). Accepts HWC and CHW, uint8 or
    /// float in [0, 1] (scaled by 255 and truncated, as openpi does; out-of-range values
    /// are clamped).
    pub fn to_rgb8(&self, field: &str) -> Result<(usize, usize, Vec<u8>), EngineError> {
        let &[a, b, c] = self.shape else {
            return Err(invalid(
                format!("{field}.shape"),
                format!(
                    "expected a rank-3 image, (H, W, 3) or (3, H, W), got shape {:?}",
                    self.shape
                ),
            ));
        };
        let chw = match (a, c) {
            (_, 3) => false,
            (3, _) => true,
            _ => {
                return Err(invalid(
                    format!("{field}.shape"),
                    format!(
                        "expected 3 colour channels, (H, W, 3) or (3, H, W), got shape {:?}",
                        self.shape
                    ),
                ))
            }
        };
        let (h, w) = if chw { (b, c) } else { (a, b) };
        if h == 0 || w == 0 {
            return Err(invalid(
                format!("{field}.shape"),
                format!(
                    "an image needs at least one row and column, got shape {:?}",
                    self.shape
                ),
            ));
        }
        let to_u8 = |v: f64| -> Result<u8, EngineError> {
            match self.dtype {
                Dtype::U8 => Ok(v as u8),
                Dtype::F32 | Dtype::F64 if v.is_finite() => Ok((v * 255.0).clamp(0.0, 255.0) as u8),
                Dtype::F32 | Dtype::F64 => Err(invalid(field, "image holds NaN or Inf")),
                Dtype::I32 | Dtype::I64 => Err(invalid(
                    format!("{field}.dtype"),
                    "an image must be uint8 or float in [0, 1]",
                )),
            }
        };
        if self.dtype == Dtype::U8 && !chw {
            return Ok((h, w, self.data.to_vec()));
        }
        let mut out = Vec::with_capacity(h * w * 3);
        for y in 0..h {
            for x in 0..w {
                for ch in 0..3 {
                    let i = if chw {
                        (ch * h + y) * w + x
                    } else {
                        (y * w + x) * 3 + ch
                    };
                    out.push(to_u8(self.get(i))?);
                }
            }
        }
        Ok((h, w, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(e: EngineError) -> String {
        match e {
            EngineError::InvalidInput { field, .. } => field,
            other => panic!("not an input error: {other}"),
        }
    }

    #[test]
    fn chw_and_float_images_become_the_same_hwc_bytes() {
        // 2x2 image, pixel (y, x) has channels (10y+x, 100+10y+x, 200+10y+x).
        let px = |y: usize, x: usize, c: usize| (c * 100 + y * 10 + x) as u8;
        let mut hwc = Vec::new();
        let mut chw = vec![0u8; 12];
        for y in 0..2 {
            for x in 0..2 {
                for c in 0..3 {
                    hwc.push(px(y, x, c));
                    chw[(c * 2 + y) * 2 + x] = px(y, x, c);
                }
            }
        }
        let shape_hwc = [2, 2, 3];
        let shape_chw = [3, 2, 2];
        let a = ArrayView::new(Dtype::U8, &shape_hwc, &hwc, "img").unwrap();
        let b = ArrayView::new(Dtype::U8, &shape_chw, &chw, "img").unwrap();
        assert_eq!(a.to_rgb8("img").unwrap(), (2, 2, hwc.clone()));
        assert_eq!(b.to_rgb8("img").unwrap(), (2, 2, hwc.clone()));
        // Float in [0, 1]: v / 255 scales back to v (plus a little, as truncation would
        // otherwise lose one level to rounding error).
        let floats: Vec<u8> = chw
            .iter()
            .flat_map(|&v| ((v as f32 + 0.5) / 255.0).to_le_bytes())
            .collect();
        let f = ArrayView::new(Dtype::F32, &shape_chw, &floats, "img").unwrap();
        assert_eq!(f.to_rgb8("img").unwrap(), (2, 2, hwc));
    }

    #[test]
    fn bad_arrays_name_the_field() {
        let data = [0u8; 8];
        let e = ArrayView::new(Dtype::U8, &[3, 3], &data, "images.cam").unwrap_err();
        assert_eq!(field_of(e), "images.cam.shape");
        let rank2 = ArrayView::new(Dtype::U8, &[2, 4], &data, "images.cam").unwrap();
        assert_eq!(
            field_of(rank2.to_rgb8("images.cam").unwrap_err()),
            "images.cam.shape"
        );
        let four = ArrayView::new(Dtype::U8, &[1, 2, 4], &data, "images.cam").unwrap();
        assert!(four
            .to_rgb8("images.cam")
            .unwrap_err()
            .to_string()
            .contains("3 colour channels"));
        let nan: Vec<u8> = [f32::NAN, 0.0, 0.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let n = ArrayView::new(Dtype::F32, &[1, 1, 3], &nan, "images.cam").unwrap();
        assert!(n
            .to_rgb8("images.cam")
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        assert_eq!(
            field_of(Dtype::parse("<U5", "state").unwrap_err()),
            "state.dtype"
        );
        // A zero-size image is the client's key's error, not the model's slot's.
        let empty = ArrayView::new(Dtype::U8, &[0, 4, 3], &[], "observation/image").unwrap();
        assert_eq!(
            field_of(empty.to_rgb8("observation/image").unwrap_err()),
            "observation/image.shape"
        );
        // A shape whose product overflows is a length mismatch, not a panic.
        let huge = [usize::MAX, 2, 3];
        assert!(ArrayView::new(Dtype::U8, &huge, &data, "x").is_err());
    }

    #[test]
    fn compressed_images_decode_and_garbage_is_rejected() {
        let mut png = Vec::new();
        let img = image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 7]));
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let (h, w, rgb) =
            decode_image(ImageEncoding::Png, 0, 0, png.clone(), "images.cam").unwrap();
        assert_eq!((h, w), (3, 5));
        assert_eq!(rgb, img.into_raw());
        let e = decode_image(ImageEncoding::Png, 4, 5, png, "images.cam").unwrap_err();
        assert_eq!(field_of(e), "images.cam.height");
        let e = decode_image(ImageEncoding::Jpeg, 0, 0, vec![1, 2, 3], "images.cam").unwrap_err();
        assert_eq!(field_of(e), "images.cam.data");
    }

    #[test]
    fn an_unknown_camera_is_refused_listing_the_models() {
        let names = ["base_0_rgb", "left_wrist_0_rgb"];
        let camera_slot = |n: &str| names.iter().position(|c| *c == n);
        let cameras = || names.iter().map(|c| c.to_string()).collect();
        let budget = ImageBudget {
            camera_slot: &camera_slot,
            cameras: &cameras,
            max_decoded_bytes: 1 << 20,
        };
        let image = || EncodedImage {
            encoding: ImageEncoding::Rgb8,
            height: 1,
            width: 1,
            bytes: vec![0; 3],
        };
        let images = [("base_0_rgb", image()), ("wrist", image())];
        let err = decode_images(images.map(|(c, i)| (c.to_string(), i)), &budget, |i, _| {
            Ok(i)
        })
        .unwrap_err();
        match err {
            EngineError::InvalidInput { field, message } => {
                assert_eq!(field, "images.wrist");
                assert!(
                    message
                        .contains("not one of the model's cameras (base_0_rgb, left_wrist_0_rgb)"),
                    "{message}"
                );
            }
            other => panic!("not an input error: {other}"),
        }
    }
}
