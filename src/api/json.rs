//! Proto3 JSON parsing with field paths in errors, so a malformed REST body gets the same violation shape as a
//! semantic error (`scene.cameras[0].data: invalid base64 ...`).

use serde::de::DeserializeOwned;

use crate::scene::FieldViolation;

/// Parses a proto3-JSON body into `T`, reporting the failing field by its proto (snake_case) path.
/// The body must be exactly one JSON value (whitespace around it allowed, nothing after it).
pub fn parse<T: DeserializeOwned>(body: &[u8]) -> Result<T, FieldViolation> {
    let de = &mut serde_json::Deserializer::from_slice(body);
    let value = serde_path_to_error::deserialize(&mut *de).map_err(|err| {
        let path = snake_path(&err.path().to_string());
        let inner = err.into_inner();
        // serde_path_to_error writes `.` for the root and `?` for a position it could not name.
        let field = path.trim_end_matches('?').trim_end_matches('.').to_string();
        FieldViolation::new(field, format!("malformed JSON: {inner}"))
    })?;
    de.end().map_err(|e| FieldViolation::new("", format!("malformed JSON: {e} after the request object")))?;
    Ok(value)
}

/// `scene.cameras[0].drivingCommand` → `scene.cameras[0].driving_command`; `.` (the root) stays as is.
fn snake_path(path: &str) -> String {
    let mut out = String::with_capacity(path.len() + 8);
    for c in path.chars() {
        if c.is_ascii_uppercase() {
            out.push('_');
            out.push(c.to_ascii_lowercase());
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::pb;

    #[test]
    fn paths_are_snake_case() {
        assert_eq!(snake_path("scene.ego.drivingCommand"), "scene.ego.driving_command");
        assert_eq!(snake_path("scene.cameras[2].data"), "scene.cameras[2].data");
    }

    #[test]
    fn bad_base64_names_the_field() {
        let body = br#"{"scene": {"cameras": [{"camera": "CAMERA_ID_CAM_F0"}, {"data": "%%%"}]}}"#;
        let err = parse::<pb::PlanRequest>(body).unwrap_err();
        assert_eq!(err.field, "scene.cameras[1].data");
    }

    #[test]
    fn unknown_enum_names_the_field() {
        let body = br#"{"scene": {"ego": {"drivingCommand": "SIDEWAYS"}}}"#;
        let err = parse::<pb::PlanRequest>(body).unwrap_err();
        assert_eq!(err.field, "scene.ego.driving_command");
    }

    #[test]
    fn unknown_field_is_rejected() {
        let err = parse::<pb::PlanRequest>(br#"{"scene": {"egoo": {}}}"#).unwrap_err();
        assert!(err.description.contains("unknown field"), "{err}");
    }

    #[test]
    fn trailing_garbage_is_refused() {
        let err = parse::<pb::PlanRequest>(br#"{"requestId": "a"} {"requestId": "b"}"#).unwrap_err();
        assert_eq!(err.field, "");
        assert!(err.description.contains("trailing"), "{err}");
        assert!(parse::<pb::PlanRequest>(b" {\"requestId\": \"a\"}\n\t ").is_ok(), "whitespace is fine");
    }

    #[test]
    fn not_json_is_reported_at_the_root() {
        let err = parse::<pb::PlanRequest>(b"{nope").unwrap_err();
        assert_eq!(err.field, "");
    }
}
