//! Field violations: the one error shape every validation step reports, so a client gets all of them at once
//! with the path of the field at fault (`scene.cameras[2].data`).

use std::fmt;

/// One invalid field: its path in the request and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldViolation {
    /// Dotted path with indices, in the proto field names (`scene.cameras[2].data`).
    pub field: String,
    /// What is wrong, for a person.
    pub description: String,
}

impl FieldViolation {
    /// A violation of `field`.
    pub fn new(field: impl Into<String>, description: impl Into<String>) -> Self {
        Self { field: field.into(), description: description.into() }
    }

    /// The same violation with `prefix.` put in front of its path (`scene` + `cameras[0]` → `scene.cameras[0]`).
    pub fn prefixed(mut self, prefix: &str) -> Self {
        if !prefix.is_empty() {
            self.field = if self.field.is_empty() { prefix.to_string() } else { format!("{prefix}.{}", self.field) };
        }
        self
    }
}

impl fmt::Display for FieldViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.description)
    }
}

/// A collector of violations, so validators can keep going after the first one.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Violations(pub Vec<FieldViolation>);

impl Violations {
    /// An empty collector.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a violation of `field`.
    pub fn push(&mut self, field: impl Into<String>, description: impl Into<String>) {
        self.0.push(FieldViolation::new(field, description));
    }

    /// Records `violations`, each with `prefix.` put in front of its path.
    pub fn extend_prefixed(&mut self, prefix: &str, violations: impl IntoIterator<Item = FieldViolation>) {
        self.0.extend(violations.into_iter().map(|v| v.prefixed(prefix)));
    }

    /// Records a violation of `field` unless `value` is finite; returns whether it was.
    pub fn check_finite(&mut self, field: impl Into<String>, value: f64) -> bool {
        let ok = value.is_finite();
        if !ok {
            self.push(field, format!("must be a finite number, got {value}"));
        }
        ok
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// `Ok(value)` when nothing was recorded, else every violation.
    pub fn into_result<T>(self, value: T) -> Result<T, Vec<FieldViolation>> {
        if self.0.is_empty() { Ok(value) } else { Err(self.0) }
    }
}
