//! The API key check every transport shares.

use axum::http::{header, HeaderMap};
use subtle::ConstantTimeEq;

/// Whether `headers` carry `authorization: Bearer KEY` (or, where openpi clients are
/// served, `Api-Key KEY`). The comparison takes the same time whatever prefix matches.
pub fn authorized(key: Option<&str>, headers: &HeaderMap, accept_api_key_scheme: bool) -> bool {
    let Some(key) = key else { return true };
    let Some(given) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let token = given.strip_prefix("Bearer ").or_else(|| {
        accept_api_key_scheme
            .then(|| given.strip_prefix("Api-Key "))
            .flatten()
    });
    token.is_some_and(|got| bool::from(got.as_bytes().ct_eq(key.as_bytes())))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(auth: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, auth.parse().unwrap());
        h
    }

    #[test]
    fn bearer_everywhere_api_key_only_where_accepted() {
        assert!(authorized(None, &HeaderMap::new(), false));
        assert!(!authorized(Some("k1"), &HeaderMap::new(), false));
        assert!(authorized(Some("k1"), &headers("Bearer k1"), false));
        assert!(!authorized(Some("k1"), &headers("Bearer k2"), false));
        assert!(!authorized(Some("k1"), &headers("Bearer k1x"), false));
        assert!(!authorized(Some("k1"), &headers("Api-Key k1"), false));
        assert!(authorized(Some("k1"), &headers("Api-Key k1"), true));
        assert!(!authorized(Some("k1"), &headers("k1"), true));
    }
}
