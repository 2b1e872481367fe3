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
    /// For the one entry past [`MAX_REPORTED_VIOLATIONS`]: how many violations it stands for (0 otherwise).
    unlisted: usize,
}

impl FieldViolation {
    /// A violation of `field`.
    pub fn new(field: impl Into<String>, description: impl Into<String>) -> Self {
        Self { field: field.into(), description: description.into(), unlisted: 0 }
    }

    /// The entry that stands for `n` violations past the cap (field `""`: it is no field of the request).
    fn unlisted(n: usize) -> Self {
        Self {
            field: String::new(),
            description: format!(
                "{n} more violation(s) not listed (only the first {MAX_REPORTED_VIOLATIONS} are reported)"
            ),
            unlisted: n,
        }
    }

    /// How many violations this entry stands for, if it is the count past the cap.
    pub fn unlisted_count(&self) -> Option<usize> {
        (self.unlisted > 0).then_some(self.unlisted)
    }

    /// The same violation with `prefix.` put in front of its path (`scene` + `cameras[0]` → `scene.cameras[0]`).
    pub fn prefixed(mut self, prefix: &str) -> Self {
        // the count of violations not listed belongs to no field
        if !prefix.is_empty() && self.unlisted_count().is_none() {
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

/// Most violations reported for one request; past it one last entry (field `""`) says how many more were
/// found, so a hostile request cannot grow the error body or the gRPC trailer without bound.
pub const MAX_REPORTED_VIOLATIONS: usize = 100;

/// A collector of violations, so validators can keep going after the first one (up to
/// [`MAX_REPORTED_VIOLATIONS`] are kept, then a count).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Violations(pub Vec<FieldViolation>);

impl Violations {
    /// An empty collector.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a violation of `field` (past the cap, only counts it).
    pub fn push(&mut self, field: impl Into<String>, description: impl Into<String>) {
        self.add(FieldViolation::new(field, description));
    }

    fn add(&mut self, f: FieldViolation) {
        // a count entry from another collector stands for that many violations
        let weight = f.unlisted_count();
        let len = self.0.len();
        if len < MAX_REPORTED_VIOLATIONS && weight.is_none() {
            self.0.push(f);
            return;
        }
        let extra = weight.unwrap_or(1);
        match self.0.last_mut() {
            Some(last)
                if len > MAX_REPORTED_VIOLATIONS
                    || (len == MAX_REPORTED_VIOLATIONS && last.unlisted_count().is_some()) =>
            {
                let n = last.unlisted_count().unwrap_or(0);
                *last = FieldViolation::unlisted(n + extra);
            }
            _ => self.0.push(FieldViolation::unlisted(extra)),
        }
    }

    /// Records `violations`, each with `prefix.` put in front of its path.
    pub fn extend_prefixed(&mut self, prefix: &str, violations: impl IntoIterator<Item = FieldViolation>) {
        for v in violations {
            self.add(v.prefixed(prefix));
        }
    }

    /// Caps an already collected list the same way (for lists built without a collector).
    pub fn capped(list: Vec<FieldViolation>) -> Vec<FieldViolation> {
        let mut c = Self::new();
        for f in list {
            c.add(f);
        }
        c.0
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn violations_are_capped_with_a_count() {
        let mut v = Violations::new();
        for i in 0..1_000_000 {
            v.push(format!("points[{i}]"), "bad");
        }
        assert_eq!(v.0.len(), MAX_REPORTED_VIOLATIONS + 1);
        assert_eq!(v.0[99].field, "points[99]");
        let last = v.0.last().unwrap();
        assert_eq!(last.field, "");
        assert!(last.description.starts_with("999900 more"), "{}", last.description);
        // merging a capped list keeps the count
        let mut outer = Violations::new();
        outer.push("first", "bad");
        outer.extend_prefixed("inner", v.0.clone());
        assert_eq!(outer.0.len(), MAX_REPORTED_VIOLATIONS + 1);
        assert!(outer.0[100].description.starts_with("999901 more"), "{}", outer.0[100].description);
        let list: Vec<FieldViolation> = (0..150).map(|i| FieldViolation::new(format!("f{i}"), "x")).collect();
        let capped = Violations::capped(list);
        assert_eq!(capped.len(), 101);
        assert!(capped[100].description.starts_with("50 more"));
    }
}
