//! `--set KEY=VALUE` overrides: KEY is a dotted path into the case (`time.end_s`,
//! `solver.tol`, `fluid_blocks[0].max_m`), VALUE a RON value (`0.5`, `[1.0, 2.0]`,
//! `Cg(tol: 1e-6, max_iter: 500)`, `None`, `Warn`). The case is taken through its serde
//! form so that the same field checks apply as for the file itself.

use crate::case::Case;
use serde_json::{Map, Value};

/// Apply one `KEY=VALUE` override, returning the new case or a message naming the problem.
pub fn apply(case: &Case, item: &str) -> Result<Case, String> {
    let (key, value_text) = item
        .split_once('=')
        .ok_or_else(|| "expected KEY=VALUE".to_string())?;
    let key = key.trim();
    if key.is_empty() {
        return Err("empty key".into());
    }
    let new_value = parse_ron_value(value_text.trim()).map_err(|e| format!("value: {e}"))?;
    let mut tree = serde_json::to_value(case).map_err(|e| e.to_string())?;
    let segments = split_path(key)?;
    set_path(&mut tree, &segments, new_value, key)?;
    serde_json::from_value::<Case>(tree).map_err(|e| format!("key `{key}`: {e}"))
}

enum Segment {
    Key(String),
    Index(usize),
}

fn split_path(key: &str) -> Result<Vec<Segment>, String> {
    let mut out = Vec::new();
    for part in key.split('.') {
        let (name, mut rest) = match part.find('[') {
            Some(p) => (&part[..p], &part[p..]),
            None => (part, ""),
        };
        if !name.is_empty() {
            if let Ok(i) = name.parse::<usize>() {
                out.push(Segment::Index(i));
            } else {
                out.push(Segment::Key(name.to_string()));
            }
        }
        while !rest.is_empty() {
            let close = rest
                .find(']')
                .ok_or_else(|| format!("unclosed `[` in `{key}`"))?;
            let idx = rest[1..close]
                .parse::<usize>()
                .map_err(|_| format!("bad index in `{key}`"))?;
            out.push(Segment::Index(idx));
            rest = &rest[close + 1..];
            if !rest.is_empty() && !rest.starts_with('[') {
                return Err(format!("bad path `{key}`"));
            }
        }
    }
    if out.is_empty() {
        return Err("empty key".into());
    }
    Ok(out)
}

/// An externally tagged enum value `{"Variant": {...}}`: paths step through the tag.
fn through_variant(v: &mut Value) -> &mut Value {
    let is_variant = matches!(v, Value::Object(m) if m.len() == 1
        && m.keys().next().is_some_and(|k| k.chars().next().is_some_and(|c| c.is_ascii_uppercase())));
    if is_variant {
        if let Value::Object(m) = v {
            return m.values_mut().next().expect("one entry");
        }
    }
    v
}

fn set_path(tree: &mut Value, path: &[Segment], value: Value, full: &str) -> Result<(), String> {
    let mut node = tree;
    for (n, seg) in path.iter().enumerate() {
        let last = n + 1 == path.len();
        match seg {
            Segment::Key(k) => {
                let inner = through_variant(node);
                let map = match inner {
                    Value::Object(m) => m,
                    _ => return Err(format!("`{full}`: `{k}` is not inside a structure")),
                };
                if !map.contains_key(k) {
                    let mut known: Vec<&str> = map.keys().map(|s| s.as_str()).collect();
                    known.sort();
                    return Err(format!(
                        "unknown key `{k}` in `{full}` (known here: {})",
                        known.join(", ")
                    ));
                }
                if last {
                    map.insert(k.clone(), value);
                    return Ok(());
                }
                node = map.get_mut(k).expect("checked");
            }
            Segment::Index(i) => {
                let arr = match node {
                    Value::Array(a) => a,
                    _ => {
                        return Err(format!(
                            "`{full}`: index [{i}] into something that is not a list"
                        ))
                    }
                };
                let len = arr.len();
                let slot = arr
                    .get_mut(*i)
                    .ok_or_else(|| format!("`{full}`: index {i} out of range (length {len})"))?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                node = slot;
            }
        }
    }
    Ok(())
}

/// Parse a RON value into the serde_json shape that serde gives the case types.
pub fn parse_ron_value(text: &str) -> Result<Value, String> {
    let mut p = Parser {
        s: text.as_bytes(),
        i: 0,
    };
    let v = p.value()?;
    p.ws();
    if p.i != p.s.len() {
        return Err(format!("unexpected text at column {}", p.i + 1));
    }
    Ok(v)
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && (self.s[self.i] as char).is_whitespace() {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }
    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(format!("expected `{}` at column {}", c as char, self.i + 1))
        }
    }
    fn ident(&mut self) -> String {
        let start = self.i;
        while self.i < self.s.len()
            && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'_')
        {
            self.i += 1;
        }
        String::from_utf8_lossy(&self.s[start..self.i]).into_owned()
    }
    fn value(&mut self) -> Result<Value, String> {
        match self.peek() {
            None => Err("missing value".into()),
            Some(b'[') => {
                self.i += 1;
                let mut items = Vec::new();
                while self.peek() != Some(b']') {
                    items.push(self.value()?);
                    if self.peek() == Some(b',') {
                        self.i += 1;
                    } else {
                        break;
                    }
                }
                self.expect(b']')?;
                Ok(Value::Array(items))
            }
            Some(b'(') => self.parenthesised(),
            Some(b'"') => {
                self.i += 1;
                let mut out = String::new();
                while let Some(&c) = self.s.get(self.i) {
                    self.i += 1;
                    match c {
                        b'"' => return Ok(Value::String(out)),
                        b'\\' => {
                            let e = *self.s.get(self.i).ok_or("unterminated string")?;
                            self.i += 1;
                            out.push(match e {
                                b'n' => '\n',
                                b't' => '\t',
                                other => other as char,
                            });
                        }
                        other => out.push(other as char),
                    }
                }
                Err("unterminated string".into())
            }
            Some(c) if c == b'-' || c == b'+' || c == b'.' || c.is_ascii_digit() => {
                let start = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_alphanumeric() || b"+-._".contains(&self.s[self.i]))
                {
                    self.i += 1;
                }
                let t = std::str::from_utf8(&self.s[start..self.i]).map_err(|e| e.to_string())?;
                let t = t.replace('_', "");
                if let Ok(i) = t.parse::<i64>() {
                    return Ok(Value::from(i));
                }
                t.parse::<f64>()
                    .ok()
                    .and_then(serde_json::Number::from_f64)
                    .map(Value::Number)
                    .ok_or_else(|| format!("`{t}` is not a number"))
            }
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => {
                let name = self.ident();
                match name.as_str() {
                    "true" => return Ok(Value::Bool(true)),
                    "false" => return Ok(Value::Bool(false)),
                    "None" => return Ok(Value::Null),
                    _ => {}
                }
                if self.peek() == Some(b'(') {
                    let inner = self.parenthesised()?;
                    if name == "Some" {
                        return Ok(match inner {
                            Value::Array(mut a) if a.len() == 1 => a.remove(0),
                            other => other,
                        });
                    }
                    let inner = match inner {
                        Value::Array(mut a) if a.len() == 1 => a.remove(0),
                        other => other,
                    };
                    let mut m = Map::new();
                    m.insert(name, inner);
                    Ok(Value::Object(m))
                } else {
                    Ok(Value::String(name))
                }
            }
            Some(c) => Err(format!(
                "unexpected `{}` at column {}",
                c as char,
                self.i + 1
            )),
        }
    }
    /// `(a: 1, b: 2)` -> object; `(1, 2)` -> array; `()` -> empty object.
    fn parenthesised(&mut self) -> Result<Value, String> {
        self.expect(b'(')?;
        let mut fields = Map::new();
        let mut items = Vec::new();
        while self.peek() != Some(b')') {
            let save = self.i;
            let mut named = false;
            if self
                .peek()
                .is_some_and(|c| c.is_ascii_alphabetic() || c == b'_')
            {
                let name = self.ident();
                if self.peek() == Some(b':') {
                    self.i += 1;
                    fields.insert(name, self.value()?);
                    named = true;
                } else {
                    self.i = save;
                }
            }
            if !named {
                items.push(self.value()?);
            }
            if self.peek() == Some(b',') {
                self.i += 1;
            } else {
                break;
            }
        }
        self.expect(b')')?;
        if !items.is_empty() && !fields.is_empty() {
            return Err("mixed named and unnamed entries in `( )`".into());
        }
        Ok(if items.is_empty() {
            Value::Object(fields)
        } else {
            Value::Array(items)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn parses_ron_values_into_serde_shapes() {
        assert_eq!(parse_ron_value("0.5").unwrap(), json!(0.5));
        assert_eq!(parse_ron_value("12").unwrap(), json!(12));
        assert_eq!(
            parse_ron_value("[1.0, -2e-3]").unwrap(),
            json!([1.0, -0.002])
        );
        assert_eq!(parse_ron_value("Warn").unwrap(), json!("Warn"));
        assert_eq!(parse_ron_value("None").unwrap(), json!(null));
        assert_eq!(parse_ron_value("Some(3)").unwrap(), json!(3));
        assert_eq!(parse_ron_value("true").unwrap(), json!(true));
        assert_eq!(parse_ron_value("\"front\"").unwrap(), json!("front"));
        assert_eq!(
            parse_ron_value("Cg(tol: 1e-6, max_iter: 10)").unwrap(),
            json!({"Cg": {"tol": 1e-6, "max_iter": 10}})
        );
        assert_eq!(
            parse_ron_value("(min_m: [0, 0])").unwrap(),
            json!({"min_m": [0, 0]})
        );
        assert!(parse_ron_value("[1, 2").is_err());
        assert!(parse_ron_value("1 2").is_err());
    }
}
