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

/// Physical ranges every number a client sends must lie in: beyond them the arithmetic downstream (f32
/// narrowing, squares in the tracker, the network's inputs) could overflow into a non-finite plan or score.
pub mod ranges {
    /// Largest speed component (m/s; 540 km/h).
    pub const MAX_SPEED_MPS: f64 = 150.0;
    /// Largest acceleration component (m/s²).
    pub const MAX_ACCEL_MPS2: f64 = 100.0;
    /// Largest map coordinate (m; UTM-sized frames fit).
    pub const MAX_COORD_M: f64 = 1e7;
    /// Largest ego-frame plan coordinate (m).
    pub const MAX_PLAN_COORD_M: f64 = 1e4;
    /// Largest angle (rad; headings may be unwrapped).
    pub const MAX_ANGLE_RAD: f64 = 1e3;
    /// Largest angular rate or acceleration (rad/s, rad/s²).
    pub const MAX_ANGULAR_RATE: f64 = 100.0;
    /// Largest object size (m).
    pub const MAX_SIZE_M: f64 = 1e3;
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

    /// Records a violation of `field` unless `value` is finite and |value| ≤ `max`; returns whether it was.
    pub fn check_range(&mut self, field: impl Into<String>, value: f64, max: f64) -> bool {
        if !value.is_finite() {
            self.push(field, format!("must be a finite number, got {value}"));
            return false;
        }
        if value.abs() > max {
            self.push(field, format!("must be within ±{max}, got {value}"));
            return false;
        }
        true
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
