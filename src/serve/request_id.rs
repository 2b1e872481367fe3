//! Request ids. A call's id is the one its client sent in `x-request-id` (an HTTP header, or gRPC metadata),
//! else the `request_id` field of its body, else a fresh UUID. The answer carries it back (the same header or
//! metadata, the response's `request_id`, and every REST error body), and every log line written while the
//! call runs carries it, through the call's tracing span.

use http::HeaderValue;

/// The header (and gRPC metadata key) that carries a request id both ways.
pub const HEADER: &str = "x-request-id";

/// Longest request id accepted from a client; a longer or non-printable one is replaced by a fresh id.
pub const MAX_LEN: usize = 256;

/// A call's request id, as a request extension (REST) or as the edge passes it on (gRPC).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestId {
    /// What the client sent in `x-request-id`, if it was usable.
    pub sent: Option<String>,
    /// The id the call goes by until its body says otherwise: `sent`, or a fresh one.
    pub id: String,
}

impl RequestId {
    /// The id of a call whose transport carried `header`.
    pub fn from_header(header: Option<&HeaderValue>) -> Self {
        let sent = header.and_then(|v| v.to_str().ok()).filter(|s| usable(s)).map(str::to_string);
        let id = sent.clone().unwrap_or_else(fresh);
        Self { sent, id }
    }

    /// Settles the id once the body is read: the transport's wins, else the body's own, else the fresh one;
    /// the body is set to it, so the response echoes it.
    pub fn settle(&mut self, body_id: &mut String) {
        match &self.sent {
            Some(sent) => *body_id = sent.clone(),
            None if !body_id.is_empty() => self.id = body_id.clone(),
            None => *body_id = self.id.clone(),
        }
    }

    /// The id as a header value (ids are printable ASCII, so this holds for every id made here).
    pub fn header_value(&self) -> Option<HeaderValue> {
        HeaderValue::from_str(&self.id).ok()
    }
}

/// Whether a client's id can be used as it is: 1 to [`MAX_LEN`] visible ASCII characters.
fn usable(s: &str) -> bool {
    !s.is_empty() && s.len() <= MAX_LEN && s.bytes().all(|b| b.is_ascii_graphic())
}

/// A fresh id (a random UUID).
pub fn fresh() -> String {
    uuid::Uuid::new_v4().to_string()
}

/// The tracing span of one call: every event inside it carries the id.
pub fn span(protocol: &'static str, method: &'static str, id: &str) -> tracing::Span {
    tracing::info_span!("request", request_id = %id, protocol, method)
}

/// The request messages that carry a `request_id` field.
pub trait HasRequestId {
    /// The field.
    fn request_id_mut(&mut self) -> &mut String;
}

macro_rules! has_request_id {
    ($($t:ty),*) => {
        $(impl HasRequestId for $t {
            fn request_id_mut(&mut self) -> &mut String {
                &mut self.request_id
            }
        })*
    };
}

has_request_id!(crate::api::pb::PlanRequest, crate::api::pb::ScoreRequest, crate::api::pb::ScoreBatchRequest);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_transport_id_wins_then_the_body_then_a_fresh_one() {
        let sent = HeaderValue::from_static("trace-42");
        let mut r = RequestId::from_header(Some(&sent));
        let mut body = "body-id".to_string();
        r.settle(&mut body);
        assert_eq!((r.id.as_str(), body.as_str()), ("trace-42", "trace-42"));

        let mut r = RequestId::from_header(None);
        let mut body = "body-id".to_string();
        r.settle(&mut body);
        assert_eq!((r.id.as_str(), body.as_str()), ("body-id", "body-id"));

        let mut r = RequestId::from_header(None);
        let fresh = r.id.clone();
        let mut body = String::new();
        r.settle(&mut body);
        assert_eq!((r.id.as_str(), body.as_str()), (fresh.as_str(), fresh.as_str()));
        assert_eq!(fresh.len(), 36);
    }

    #[test]
    fn unusable_ids_are_replaced() {
        let long = HeaderValue::from_str(&"x".repeat(MAX_LEN + 1)).unwrap();
        let spaced = HeaderValue::from_static("a b");
        for v in [long, spaced] {
            let r = RequestId::from_header(Some(&v));
            assert_eq!(r.sent, None);
            assert_eq!(r.id.len(), 36);
        }
        let ok = HeaderValue::from_str(&"x".repeat(MAX_LEN)).unwrap();
        assert!(RequestId::from_header(Some(&ok)).sent.is_some());
    }
}
