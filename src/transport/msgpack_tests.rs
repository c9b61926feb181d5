//! Unit tests of the msgpack-numpy reader: element counts, arrays, hostile documents, key lookup.

use super::*;

#[test]
fn element_counts_bound_what_a_body_may_build() {
    // Every kind of value counts once; the count agrees with what rmpv decodes.
    let doc = Value::Map(vec![
        (Value::from("a"), Value::Array(vec![Value::Nil; 5])),
        (Value::from("b"), Value::Binary(vec![0; 300])),
        (Value::from("c"), Value::F64(1.5)),
        (Value::from("d"), Value::Ext(3, vec![1, 2, 3, 4])),
        (Value::from("e"), Value::from(-70000i64)),
    ]);
    let bytes = encode(&doc);
    // The map, 5 keys, the array and its 5 items, and 4 other values.
    assert!(count_elements(&bytes, 16).is_ok());
    assert!(count_elements(&bytes, 15)
        .unwrap_err()
        .contains("more than 15"));
    assert!(decode(&bytes).is_ok());
    // A body of a million nils is refused before anything is built.
    let mut nils = vec![0xdd];
    nils.extend(1_000_000u32.to_be_bytes());
    nils.extend(vec![0xc0; 1_000_000]);
    let e = decode(&nils).unwrap_err().to_string();
    assert!(e.contains("more than 100000 elements"), "{e}");
    // Lengths that run past the end are malformed, not a panic or a huge skip.
    assert!(count_elements(&[0xc6, 0xff, 0xff, 0xff, 0xff], 16).is_err());
    assert!(count_elements(&[0xdf, 0xff, 0xff, 0xff, 0xff], 16).is_err());
    assert!(count_elements(&[0xc1], 16).is_err());
    assert!(count_elements(&[], 16).is_err());
}

#[test]
fn encodes_actions_byte_for_byte_as_msgpack_numpy() {
    // The example of the openpi wire reference: {"actions": float32 [[1, 2]]}.
    let v = str_map([("actions", f32_array(&[1.0, 2.0], &[1, 2]))]);
    let mut expected = vec![0x81, 0xa7];
    expected.extend(b"actions");
    expected.extend([0x84, 0xc4, 0x0b]);
    expected.extend(b"__ndarray__");
    expected.extend([0xc3, 0xc4, 0x04]);
    expected.extend(b"data");
    expected.extend([0xc4, 0x08, 0, 0, 0x80, 0x3f, 0, 0, 0, 0x40, 0xc4, 0x05]);
    expected.extend(b"dtype");
    expected.extend([0xa3]);
    expected.extend(b"<f4");
    expected.extend([0xc4, 0x05]);
    expected.extend(b"shape");
    expected.extend([0x92, 0x01, 0x02]);
    assert_eq!(encode(&v), expected);
}

#[test]
fn arrays_round_trip_and_bad_ones_name_the_field() {
    let v = f32_array(&[1.5, -2.0, 3.0], &[3]);
    let back = decode(&encode(&v)).unwrap();
    assert_eq!(floats(&back, "state").unwrap(), vec![1.5, -2.0, 3.0]);
    // Shape disagreeing with the data length.
    let Value::Map(mut m) = v.clone() else {
        unreachable!()
    };
    m[3].1 = Value::Array(vec![Value::from(4)]);
    let e = ndarray(&Value::Map(m), "state").unwrap_err().to_string();
    assert!(e.contains("state.shape"), "{e}");
    // A dtype the server does not take.
    let Value::Map(mut m) = v else { unreachable!() };
    m[2].1 = Value::from("<U3");
    let e = ndarray(&Value::Map(m), "state").unwrap_err().to_string();
    assert!(e.contains("state.dtype"), "{e}");
    // Plain msgpack numbers are state too.
    let list = Value::Array(vec![Value::from(1), Value::F64(0.5)]);
    assert_eq!(floats(&list, "state").unwrap(), vec![1.0, 0.5]);
    assert!(floats(&Value::from("x"), "state").is_err());
}

#[test]
fn malformed_and_hostile_documents_are_errors() {
    assert!(decode(&[]).is_err()); // empty body
    assert!(decode(&[0x92, 0x01]).is_err()); // truncated array
    assert!(decode(&[0x01, 0x02]).is_err()); // trailing bytes
                                             // A bin claiming 4 GiB must fail on the short read, not allocate it.
    assert!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0x00]).is_err());
    // Deep nesting is bounded.
    let deep = vec![0x91u8; 10_000];
    assert!(decode(&deep).is_err());
}

#[test]
fn lookup_finds_literal_and_nested_keys_in_document_order() {
    let cam = f32_array(&[0.0; 3], &[1, 1, 3]);
    let obs = str_map([
        ("images", str_map([("cam_high", cam.clone())])),
        ("observation/image", Value::from(1u64)),
        ("observation", str_map([("image", Value::from(2u64))])),
        ("state", f32_array(&[0.0], &[1])),
    ]);
    assert_eq!(lookup(&obs, "images/cam_high"), Some(&cam));
    // The literal key comes first in the document, so it wins.
    assert_eq!(lookup(&obs, "observation/image"), Some(&Value::from(1u64)));
    // A branch is not a value, an array is not a branch, and a prefix is not a key.
    assert_eq!(lookup(&obs, "images"), None);
    assert_eq!(lookup(&obs, "images/cam_high/data"), None);
    assert_eq!(lookup(&obs, "observation/imag"), None);
    assert!(lookup(&obs, "state").is_some());
    assert_eq!(
        listed_keys(&obs),
        [
            "images/cam_high",
            "observation/image",
            "observation/image",
            "state"
        ]
    );
}

#[test]
fn listed_keys_are_bounded_in_count_and_length() {
    let long = "é".repeat(100);
    let obs = Value::Map(
        (0..50u32)
            .map(|i| (Value::from(format!("{long}{i}")), Value::Nil))
            .collect(),
    );
    let keys = listed_keys(&obs);
    assert_eq!(keys.len(), LISTED_KEYS + 1);
    assert_eq!(keys.last().map(String::as_str), Some("..."));
    assert!(
        keys.iter().all(|k| k.len() <= SHOWN_KEY_BYTES + 3),
        "{keys:?}"
    );
    assert_eq!(shown("short"), "short");
}
