//! JSON objects read as objects only. serde's derived structs also accept an array,
//! filling their fields by position, so `"rtc": []` would turn real-time chunking on with
//! every number estimated and `"rtc": [3, 2]` would read as `executed: 3, delay: 2`. The
//! body, its images and its `rtc` go through these instead.

use std::fmt;
use std::marker::PhantomData;

use serde::de::value::MapAccessDeserializer;
use serde::de::{Deserialize, Deserializer, MapAccess, Visitor};

struct MapVisitor<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for MapVisitor<T> {
    type Value = T;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(MapAccessDeserializer::new(map))
    }
}

/// `T` from a JSON object; anything else is an error naming what was given.
pub fn object<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<T, D::Error> {
    d.deserialize_map(MapVisitor(PhantomData))
}

/// A `T` that only a JSON object makes (for a map's values).
#[derive(Debug)]
pub struct Object<T>(pub T);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Object<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        object(d).map(Object)
    }
}

struct OptionVisitor<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for OptionVisitor<T> {
    type Value = Option<T>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object or null")
    }

    fn visit_none<E: serde::de::Error>(self) -> Result<Option<T>, E> {
        Ok(None)
    }

    fn visit_unit<E: serde::de::Error>(self) -> Result<Option<T>, E> {
        Ok(None)
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Option<T>, D::Error> {
        object(d).map(Some)
    }
}

/// An optional `T`: null (or absent, with `#[serde(default)]`) is None, an object is
/// read, anything else is an error.
pub fn optional_object<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<T>, D::Error> {
    d.deserialize_option(OptionVisitor(PhantomData))
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        #[serde(default)]
        a: Option<u32>,
        #[serde(default)]
        b: Option<u32>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    struct Outer {
        #[serde(default, deserialize_with = "super::optional_object")]
        inner: Option<Inner>,
    }

    fn parse(json: &str) -> Result<Outer, String> {
        serde_json::from_str(json).map_err(|e| e.to_string())
    }

    #[test]
    fn only_objects_and_null_are_read() {
        assert_eq!(parse("{}").unwrap().inner, None);
        assert_eq!(parse(r#"{"inner": null}"#).unwrap().inner, None);
        assert_eq!(
            parse(r#"{"inner": {}}"#).unwrap().inner,
            Some(Inner::default())
        );
        let read = parse(r#"{"inner": {"b": 2}}"#).unwrap().inner.unwrap();
        assert_eq!((read.a, read.b), (None, Some(2)));
        // A derived struct alone would take these by position.
        for bad in [
            r#"{"inner": []}"#,
            r#"{"inner": [3, 2]}"#,
            r#"{"inner": 1}"#,
        ] {
            let e = parse(bad).unwrap_err();
            assert!(e.contains("expected an object"), "{bad}: {e}");
        }
        let e = parse(r#"{"inner": {"c": 1}}"#).unwrap_err();
        assert!(e.contains("unknown field `c`"), "{e}");
    }

    #[test]
    fn an_act_body_names_an_rtc_that_is_not_an_object() {
        use crate::engine::EngineError;
        use crate::transport::http::ActBody;
        for rtc in ["[]", "[3, 2]", "true"] {
            let body = format!(r#"{{"images": {{}}, "rtc": {rtc}}}"#);
            match ActBody::parse(body.as_bytes()) {
                Err(EngineError::InvalidInput { field, message }) => {
                    assert_eq!(field, "rtc", "{message}");
                    assert!(message.contains("expected an object"), "{message}");
                }
                other => panic!("{rtc}: {other:?}"),
            }
        }
        // Nor is the body or an image taken by position.
        for (body, field) in [
            (r#"[{"base_0_rgb": {"data": ""}}]"#, "body"),
            (
                r#"{"images": {"base_0_rgb": [2, 2, "rgb8", "AAAA"]}}"#,
                "images.base_0_rgb",
            ),
        ] {
            match ActBody::parse(body.as_bytes()) {
                Err(EngineError::InvalidInput { field: f, message }) => {
                    assert_eq!(f, field, "{message}");
                    assert!(message.contains("expected an object"), "{message}");
                }
                other => panic!("{body}: {other:?}"),
            }
        }
        let body = br#"{"images": {}, "rtc": {"executed": 3}}"#;
        let rtc = ActBody::parse(body).unwrap().rtc.unwrap();
        assert_eq!((rtc.executed, rtc.delay), (Some(3), None));
        assert!(ActBody::parse(br#"{"images": {}, "rtc": null}"#)
            .unwrap()
            .rtc
            .is_none());
    }
}
