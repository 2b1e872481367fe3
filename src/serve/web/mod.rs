//! The web page at `GET /`: one HTML file (inline CSS and script, no external resources, so it works
//! offline) that loads the built-in example or a request the user gives, plans it through `POST /v1/plan` with
//! `options.render`, and shows the picture, the scores, the timings, the warnings and the server's field
//! errors, beside live figures read from `/metrics`. Both files are compiled into the binary.

use axum::{
    http::{HeaderValue, header},
    response::{IntoResponse, Response},
};

/// The page.
pub const INDEX_HTML: &str = include_str!("index.html");

/// The built-in example request (`examples/plan_request.json`, made by `drama synth`).
pub const EXAMPLE_REQUEST: &[u8] = include_bytes!("../../../examples/plan_request.json");

fn with_type(body: Response, content_type: &'static str) -> Response {
    let mut r = body;
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    // the page loads nothing from elsewhere and may not be framed by another site
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:; \
             connect-src 'self'; frame-ancestors 'none'",
        ),
    );
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    r
}

/// `GET /`.
pub async fn index() -> Response {
    with_type(INDEX_HTML.into_response(), "text/html; charset=utf-8")
}

/// `GET /v1/example`.
pub async fn example() -> Response {
    with_type(EXAMPLE_REQUEST.into_response(), "application/json")
}
