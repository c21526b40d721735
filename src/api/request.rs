//! Reading what a request says beside its body: query parameters (named in errors) and
//! headers (for the impact record). Shared by the handlers, the record's routes and the
//! stream.

use axum::http::HeaderMap;

use super::error::ApiError;

/// A header's value as text, at most 120 characters (for the impact record).
pub fn header_text(h: &HeaderMap, name: &str) -> Option<String> {
    h.get(name)
        .and_then(|v| v.to_str().ok())
        .map(|v| v.chars().take(120).collect::<String>())
        .filter(|v| !v.is_empty())
}

/// The query string of `uri` as `T`, an error naming the parameter (of `accepted`) at fault.
pub fn query_params<T: serde::de::DeserializeOwned>(
    uri: &axum::http::Uri,
    accepted: &[&str],
) -> Result<T, ApiError> {
    axum::extract::Query::<T>::try_from_uri(uri)
        .map(|q| q.0)
        .map_err(|e| {
            // "Failed to deserialize query string: FIELD: what" -> the field by name.
            let text = e.body_text();
            let what = text
                .split_once("query string: ")
                .map_or(text.as_str(), |(_, w)| w);
            // The detail names the field once (`ApiError::invalid` puts it in front).
            let (field, what) = what
                .split_once(':')
                .map(|(f, rest)| (f.trim(), rest.trim()))
                .filter(|(f, _)| accepted.contains(f))
                .unwrap_or(("query", what));
            ApiError::invalid(
                field,
                format!("{what}; accepted parameters: {}", accepted.join(", ")),
            )
        })
}
