//! Seeded mutators: raw bytes, the protobuf wire format (schema-free: fields are parsed as tag, wire type and
//! value, and mutated as what they are, recursing into length-delimited fields that parse as messages), and
//! JSON (parsed into a value tree, nodes mutated by kind). Deterministic from the seed, so a finding can be
//! replayed with the same `--seed`.

/// A small deterministic generator (splitmix64).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`0` when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next_u64() % n as u64) as usize }
    }

    /// True with probability 1/`n`.
    pub fn one_in(&mut self, n: usize) -> bool {
        self.below(n) == 0
    }

    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

/// Numbers that break arithmetic: zeros, extremes, non-finite, values finite in f64 but not in f32.
const F64S: &[f64] = &[
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    1e-300,
    1e20,
    -1e20,
    1e39,
    -1e39,
    1e308,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    3.4028235e38,
    1e7,
    150.0,
];

/// Integers at the edges of their types.
const INTS: &[u64] = &[
    0,
    1,
    2,
    0x7F,
    0x80,
    0xFF,
    0xFFFF,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    u64::MAX,
    u64::MAX - 1,
    1 << 31,
    1 << 32,
    1 << 63,
    1_000_000,
];

/// One byte-level mutation of `data` (bit flip, byte set, insert, delete, duplicate, interesting integer,
/// truncate, splice with `other`).
pub fn bytes(rng: &mut Rng, data: &mut Vec<u8>, other: &[u8], max_len: usize) {
    let len = data.len();
    match rng.below(9) {
        0 if len > 0 => {
            let i = rng.below(len);
            data[i] ^= 1 << rng.below(8);
        }
        1 if len > 0 => {
            let i = rng.below(len);
            data[i] = rng.next_u64() as u8;
        }
        2 => {
            let at = rng.below(len + 1);
            let n = 1 + rng.below(16);
            let fill: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
            data.splice(at..at, fill);
        }
        3 if len > 0 => {
            let at = rng.below(len);
            let n = 1 + rng.below((len - at).min(64));
            data.drain(at..at + n);
        }
        4 if len > 0 => {
            let at = rng.below(len);
            let n = 1 + rng.below((len - at).min(256));
            let chunk = data[at..at + n].to_vec();
            let to = rng.below(len + 1);
            data.splice(to..to, chunk);
        }
        5 if len >= 8 => {
            let at = rng.below(len - 7);
            let v = *rng.pick(INTS);
            data[at..at + 8].copy_from_slice(&v.to_le_bytes());
        }
        6 if len > 0 => data.truncate(rng.below(len)),
        7 if !other.is_empty() => {
            let at = rng.below(len + 1);
            let from = rng.below(other.len());
            let n = 1 + rng.below((other.len() - from).min(512));
            data.truncate(at);
            data.extend_from_slice(&other[from..from + n]);
        }
        _ => {
            let at = rng.below(len + 1);
            let v = *rng.pick(F64S);
            let b = if rng.one_in(2) { v.to_le_bytes().to_vec() } else { (v as f32).to_le_bytes().to_vec() };
            data.splice(at..at, b);
        }
    }
    data.truncate(max_len);
}

// ---------------------------------------------------------------------------------------------------------------
// The protobuf wire format, without a schema.

#[derive(Debug, Clone)]
enum Value {
    Varint(u64),
    Fixed64(u64),
    Bytes(Vec<u8>),
    Fixed32(u32),
}

#[derive(Debug, Clone)]
struct Field {
    number: u64,
    value: Value,
}

fn read_varint(data: &[u8], pos: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *data.get(*pos)?;
        *pos += 1;
        v |= u64::from(b & 0x7F) << shift;
        if b < 0x80 {
            return Some(v);
        }
    }
    None
}

fn write_varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Parses a whole message as fields (`None` if it is not one).
fn parse(data: &[u8]) -> Option<Vec<Field>> {
    let mut pos = 0;
    let mut fields = Vec::new();
    while pos < data.len() {
        let key = read_varint(data, &mut pos)?;
        let (number, wire) = (key >> 3, key & 7);
        if number == 0 {
            return None;
        }
        let value = match wire {
            0 => Value::Varint(read_varint(data, &mut pos)?),
            1 => {
                let b = data.get(pos..pos + 8)?;
                pos += 8;
                Value::Fixed64(u64::from_le_bytes(b.try_into().ok()?))
            }
            2 => {
                let n = usize::try_from(read_varint(data, &mut pos)?).ok()?;
                let b = data.get(pos..pos.checked_add(n)?)?;
                pos += n;
                Value::Bytes(b.to_vec())
            }
            5 => {
                let b = data.get(pos..pos + 4)?;
                pos += 4;
                Value::Fixed32(u32::from_le_bytes(b.try_into().ok()?))
            }
            _ => return None,
        };
        fields.push(Field { number, value });
    }
    Some(fields)
}

fn serialize(fields: &[Field]) -> Vec<u8> {
    let mut out = Vec::new();
    for f in fields {
        let wire = match f.value {
            Value::Varint(_) => 0,
            Value::Fixed64(_) => 1,
            Value::Bytes(_) => 2,
            Value::Fixed32(_) => 5,
        };
        write_varint((f.number << 3) | wire, &mut out);
        match &f.value {
            Value::Varint(v) => write_varint(*v, &mut out),
            Value::Fixed64(v) => out.extend_from_slice(&v.to_le_bytes()),
            Value::Bytes(b) => {
                write_varint(b.len() as u64, &mut out);
                out.extend_from_slice(b);
            }
            Value::Fixed32(v) => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    out
}

/// One structure-aware mutation of a protobuf message: a field's value replaced by an interesting one of its
/// kind, a field dropped, duplicated or repeated many times, a nested message mutated, a field number
/// changed; falls back to a byte mutation when `data` does not parse.
pub fn protobuf(rng: &mut Rng, data: &mut Vec<u8>, other: &[u8], max_len: usize) {
    let Some(mut fields) = parse(data).filter(|f| !f.is_empty()) else {
        bytes(rng, data, other, max_len);
        return;
    };
    mutate_fields(rng, &mut fields, 0);
    *data = serialize(&fields);
    data.truncate(max_len);
}

fn mutate_fields(rng: &mut Rng, fields: &mut Vec<Field>, depth: usize) {
    let i = rng.below(fields.len());
    match rng.below(8) {
        0 => {
            fields.remove(i);
        }
        1 => {
            let f = fields[i].clone();
            let n = if rng.one_in(4) { 1 + rng.below(2000) } else { 1 };
            for _ in 0..n {
                fields.insert(i, f.clone());
            }
        }
        2 => fields[i].number = if rng.one_in(2) { 1 + rng.below(20) as u64 } else { 1 + rng.below(1 << 20) as u64 },
        3 => {
            let j = rng.below(fields.len());
            fields.swap(i, j);
        }
        _ => {
            let f = &mut fields[i];
            match &mut f.value {
                Value::Varint(v) => *v = if rng.one_in(2) { *rng.pick(INTS) } else { rng.next_u64() >> rng.below(64) },
                Value::Fixed64(v) => *v = rng.pick(F64S).to_bits(),
                Value::Fixed32(v) => *v = (*rng.pick(F64S) as f32).to_bits(),
                Value::Bytes(b) => match parse(b).filter(|n| !n.is_empty() && depth < 8) {
                    // a nested message (a packed array or a string may parse too; mutating it as fields is
                    // still a mutation)
                    Some(mut nested) if !rng.one_in(4) => {
                        mutate_fields(rng, &mut nested, depth + 1);
                        *b = serialize(&nested);
                    }
                    _ => {
                        let other = b.clone();
                        bytes(rng, b, &other, 1 << 20);
                    }
                },
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// JSON.

/// One structure-aware mutation of a JSON document: a number replaced by an extreme (or a string spelling a
/// non-finite one), a string by a long or odd one, an array element dropped or repeated, an object key
/// dropped, renamed or given a value of another type; falls back to a byte mutation when `data` does not
/// parse.
pub fn json(rng: &mut Rng, data: &mut Vec<u8>, other: &[u8], max_len: usize) {
    let Ok(mut v) = serde_json::from_slice::<serde_json::Value>(data) else {
        bytes(rng, data, other, max_len);
        return;
    };
    let n = count(&v);
    let target = rng.below(n);
    let mut seen = 0;
    mutate_node(rng, &mut v, target, &mut seen);
    *data = serde_json::to_vec(&v).unwrap_or_default();
    data.truncate(max_len);
}

fn count(v: &serde_json::Value) -> usize {
    1 + match v {
        serde_json::Value::Array(a) => a.iter().map(count).sum(),
        serde_json::Value::Object(o) => o.values().map(count).sum(),
        _ => 0,
    }
}

fn odd_value(rng: &mut Rng) -> serde_json::Value {
    use serde_json::json;
    match rng.below(10) {
        0 => json!(null),
        1 => json!(true),
        2 => json!([]),
        3 => json!({}),
        4 => json!("NaN"),
        5 => json!("Infinity"),
        6 => json!("-1e39"),
        7 => serde_json::Value::String("\u{0}\u{ffff}é".repeat(1 + rng.below(100))),
        8 => json!(u64::MAX),
        _ => json!(-1),
    }
}

fn mutate_node(rng: &mut Rng, v: &mut serde_json::Value, target: usize, seen: &mut usize) -> bool {
    if *seen == target {
        *v = match v {
            serde_json::Value::Number(_) => match serde_json::Number::from_f64(*rng.pick(F64S)) {
                Some(n) if !rng.one_in(4) => serde_json::Value::Number(n),
                _ => odd_value(rng),
            },
            serde_json::Value::String(s) => {
                if rng.one_in(2) {
                    serde_json::Value::String(s.repeat(1 + rng.below(50)))
                } else {
                    odd_value(rng)
                }
            }
            serde_json::Value::Array(a) if !a.is_empty() => {
                let mut a = std::mem::take(a);
                let i = rng.below(a.len());
                if rng.one_in(2) {
                    a.remove(i);
                } else {
                    let e = a[i].clone();
                    for _ in 0..1 + rng.below(500) {
                        a.push(e.clone());
                    }
                }
                serde_json::Value::Array(a)
            }
            serde_json::Value::Object(o) if !o.is_empty() => {
                let mut o = std::mem::take(o);
                let key = o.keys().nth(rng.below(o.len())).cloned().unwrap_or_default();
                match rng.below(3) {
                    0 => {
                        o.remove(&key);
                    }
                    1 => {
                        if let Some(val) = o.remove(&key) {
                            o.insert(format!("{key}_"), val);
                        }
                    }
                    _ => {
                        o.insert(key, odd_value(rng));
                    }
                }
                serde_json::Value::Object(o)
            }
            _ => odd_value(rng),
        };
        return true;
    }
    *seen += 1;
    match v {
        serde_json::Value::Array(a) => a.iter_mut().any(|x| mutate_node(rng, x, target, seen)),
        serde_json::Value::Object(o) => o.values_mut().any(|x| mutate_node(rng, x, target, seen)),
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wire_format_round_trips_and_mutations_are_deterministic() {
        use prost::Message;
        let msg = crate::api::pb::EgoStatus {
            velocity: Some(crate::api::pb::Vector2 { x: 3.5, y: -1.0 }),
            acceleration: None,
            driving_command: 2,
        };
        let bytes = msg.encode_to_vec();
        assert_eq!(serialize(&parse(&bytes).unwrap()), bytes);
        let run = |seed| {
            let mut rng = Rng::new(seed);
            let mut d = bytes.clone();
            for _ in 0..50 {
                protobuf(&mut rng, &mut d, &bytes, 1 << 16);
            }
            d
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        let mut rng = Rng::new(1);
        let mut doc = br#"{"a": [1, 2, {"b": "c"}], "d": 4.5}"#.to_vec();
        for _ in 0..100 {
            json(&mut rng, &mut doc, b"{}", 1 << 16);
        }
        assert!(doc.len() <= 1 << 16);
    }
}
