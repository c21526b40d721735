//! Errors as RFC 9457 `application/problem+json`, and the JSON extractor that gives malformed,
//! oversized and mistyped bodies the same shape.

use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::{InvalidField, SimError};
use crate::identify::IdentifyError;

/// An RFC 9457 problem document.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, ToSchema)]
pub struct Problem {
    /// Stable URI reference naming the problem class, e.g. `/problems/invalid-field`.
    #[serde(rename = "type")]
    pub type_: String,
    /// Short summary of the class.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong in this request, naming the field and what is accepted.
    pub detail: String,
    /// The offending request field (JSON path), when there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// Every error a handler can return.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    status: StatusCode,
    slug: &'static str,
    title: &'static str,
    detail: String,
    field: Option<String>,
    retry_after: Option<u32>,
}

impl ApiError {
    fn new(
        status: StatusCode,
        slug: &'static str,
        title: &'static str,
        detail: impl Into<String>,
    ) -> Self {
        ApiError {
            status,
            slug,
            title,
            detail: detail.into(),
            field: None,
            retry_after: None,
        }
    }

    /// 400: the body is not valid JSON.
    pub fn malformed(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::BAD_REQUEST,
            "malformed-json",
            "Malformed JSON",
            detail,
        )
    }

    /// 413: the body exceeds the limit.
    pub fn too_large(limit: usize) -> Self {
        Self::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body-too-large",
            "Request body too large",
            format!("the body exceeds the limit of {limit} bytes; send a shorter trace or raise --body-limit-bytes"),
        )
    }

    /// 415: wrong content type.
    pub fn unsupported_media(got: &str) -> Self {
        Self::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            "Unsupported media type",
            format!("Content-Type {got:?} is not accepted: send application/json (and, for POST /v1/identify, text/csv or application/x-uff)"),
        )
    }

    /// 422: a field parses but makes no sense.
    pub fn invalid(field: impl Into<String>, detail: impl Into<String>) -> Self {
        let field = field.into();
        let detail = format!("{field}: {}", detail.into());
        ApiError {
            field: Some(field),
            ..Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid-field",
                "Invalid request field",
                detail,
            )
        }
    }

    /// 422: the body's shape is wrong (missing field, wrong type, unknown field).
    pub fn schema(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
            "Request body does not match the schema",
            detail,
        )
    }

    /// 422: the named map is not loaded.
    pub fn unknown_map(id: &str, known: &[String]) -> Self {
        ApiError {
            field: Some("map_id".into()),
            ..Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unknown-map",
                "Unknown map",
                format!(
                    "map_id: no map {id:?} is loaded; loaded: {}",
                    known.join(", ")
                ),
            )
        }
    }

    /// 404: no such resource.
    pub fn not_found(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not-found", "Not found", detail)
    }

    /// 405.
    pub fn method_not_allowed(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method-not-allowed",
            "Method not allowed",
            detail,
        )
    }

    /// 401: the API key is missing or wrong.
    pub fn unauthorized() -> Self {
        Self::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "API key required",
            "this endpoint needs the server's API key in the X-Api-Key header (or Authorization: Bearer)",
        )
    }

    /// 409: the resource exists already.
    pub fn conflict(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, "conflict", "Conflict", detail)
    }

    /// 503: the compute pool is saturated; retry later.
    pub fn overloaded() -> Self {
        ApiError {
            retry_after: Some(1),
            ..Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "overloaded",
                "Server overloaded",
                "all compute slots are busy; retry shortly",
            )
        }
    }

    /// 503: the request did not finish within the server's time limit.
    pub fn timeout(secs: f64) -> Self {
        ApiError {
            retry_after: Some(1),
            ..Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "timeout",
                "Request timed out",
                format!("the request did not complete within {secs} s"),
            )
        }
    }

    /// 500: a bug.
    pub fn internal(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "Internal server error",
            detail,
        )
    }

    /// The status code.
    pub fn status(&self) -> StatusCode {
        self.status
    }

    /// The problem document.
    pub fn problem(&self) -> Problem {
        Problem {
            type_: format!("/problems/{}", self.slug),
            title: self.title.into(),
            status: self.status.as_u16(),
            detail: self.detail.clone(),
            field: self.field.clone(),
        }
    }
}

impl From<InvalidField> for ApiError {
    fn from(e: InvalidField) -> Self {
        ApiError::invalid(e.field, e.message)
    }
}

impl From<SimError> for ApiError {
    fn from(e: SimError) -> Self {
        match e {
            SimError::Invalid(f) => f.into(),
            other => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "simulation-failed",
                "Simulation failed",
                other.to_string(),
            ),
        }
    }
}

impl From<IdentifyError> for ApiError {
    fn from(e: IdentifyError) -> Self {
        match e {
            IdentifyError::Invalid(f) => f.into(),
            IdentifyError::TooShort(d) => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "trace-too-short",
                "Trace too short",
                d,
            ),
            IdentifyError::NoImpact(d) => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "no-impact",
                "No impact found",
                d,
            ),
            IdentifyError::NotApplicable(d) => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "method-not-applicable",
                "Method not applicable",
                d,
            ),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut resp = (self.status, body).into_response();
        resp.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(s) = self.retry_after {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        resp
    }
}

/// JSON body extractor: 415 for a wrong content type, 413 over the body limit, 400 for
/// malformed JSON, 422 for a body of the wrong shape, all as problem+json.
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    S: Send + Sync,
    T: DeserializeOwned,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let mime = ct
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if mime != "application/json"
            && !(mime.starts_with("application/") && mime.ends_with("+json"))
        {
            return Err(ApiError::unsupported_media(&ct));
        }
        let bytes = read_body(req, state).await?;
        match serde_json::from_slice::<T>(&bytes) {
            Ok(v) => Ok(ApiJson(v)),
            Err(e) => Err(match e.classify() {
                serde_json::error::Category::Data => ApiError::schema(e.to_string()),
                // Valid JSON syntax, but a number no f64 can hold (JSON has no NaN or Inf).
                _ if e.to_string().starts_with("number out of range") => {
                    ApiError::schema(format!("{e}: numbers must be finite"))
                }
                _ => ApiError::malformed(e.to_string()),
            }),
        }
    }
}

/// Reads the whole body within the server's limit: 413 over it, 400 when it cannot be read.
pub async fn read_body<S: Send + Sync>(
    req: Request,
    state: &S,
) -> Result<axum::body::Bytes, ApiError> {
    let limit = req
        .extensions()
        .get::<BodyLimit>()
        .map(|b| b.0)
        .unwrap_or(0);
    axum::body::Bytes::from_request(req, state)
        .await
        .map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::too_large(limit)
            } else {
                ApiError::malformed(format!("could not read the body: {e}"))
            }
        })
}

/// The body limit in force, carried in request extensions for error messages.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimit(pub usize);
