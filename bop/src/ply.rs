//! A general PLY reader and writer (ASCII, binary little- and big-endian; every scalar type of
//! the PLY spec under both its old and its sized names; list properties). BOP models and the
//! standard 3DGS `gaussians.ply` are both read through it.

use super::{BopError, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    /// The classic names, which the BOP toolkit's reader understands.
    fn name(self) -> &'static str {
        match self {
            ScalarType::I8 => "char",
            ScalarType::U8 => "uchar",
            ScalarType::I16 => "short",
            ScalarType::U16 => "ushort",
            ScalarType::I32 => "int",
            ScalarType::U32 => "uint",
            ScalarType::F32 => "float",
            ScalarType::F64 => "double",
        }
    }

    fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, ScalarType::F32 | ScalarType::F64)
    }
}

/// Values of one property over all rows of an element.
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    F32(Vec<f32>),
    F64(Vec<f64>),
    /// Any integer type, widened.
    Int(Vec<i64>),
    /// A list property: row `i` holds `values[offsets[i]..offsets[i + 1]]`.
    List {
        offsets: Vec<usize>,
        values: Vec<f64>,
    },
}

impl Column {
    pub fn len(&self) -> usize {
        match self {
            Column::F32(v) => v.len(),
            Column::F64(v) => v.len(),
            Column::Int(v) => v.len(),
            Column::List { offsets, .. } => offsets.len().saturating_sub(1),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Scalar values as f64 (None for a list).
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        Some(match self {
            Column::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Column::F64(v) => v.clone(),
            Column::Int(v) => v.iter().map(|&x| x as f64).collect(),
            Column::List { .. } => return None,
        })
    }

    /// Scalar values as f32 (None for a list).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        Some(match self {
            Column::F32(v) => v.clone(),
            Column::F64(v) => v.iter().map(|&x| x as f32).collect(),
            Column::Int(v) => v.iter().map(|&x| x as f32).collect(),
            Column::List { .. } => return None,
        })
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum PropertyType {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Property {
    pub name: String,
    pub ty: PropertyType,
    pub data: Column,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Element {
    pub name: String,
    pub count: usize,
    pub properties: Vec<Property>,
}

impl Element {
    pub fn new(name: &str, count: usize) -> Self {
        Element {
            name: name.into(),
            count,
            properties: Vec::new(),
        }
    }

    pub fn property(&self, name: &str) -> Option<&Property> {
        self.properties.iter().find(|p| p.name == name)
    }

    /// Add a scalar property; `data` must have `count` values.
    pub fn push_scalar(&mut self, name: &str, ty: ScalarType, data: Column) {
        assert_eq!(data.len(), self.count, "property {name}: wrong length");
        self.properties.push(Property {
            name: name.into(),
            ty: PropertyType::Scalar(ty),
            data,
        });
    }

    /// Add a list property from per-row lists.
    pub fn push_list(&mut self, name: &str, count: ScalarType, item: ScalarType, rows: &[&[f64]]) {
        assert_eq!(rows.len(), self.count, "property {name}: wrong length");
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        let mut values = Vec::new();
        offsets.push(0);
        for r in rows {
            values.extend_from_slice(r);
            offsets.push(values.len());
        }
        self.properties.push(Property {
            name: name.into(),
            ty: PropertyType::List { count, item },
            data: Column::List { offsets, values },
        });
    }
}

/// A whole PLY file.
#[derive(Clone, Debug, PartialEq)]
pub struct Ply {
    pub format: Format,
    pub comments: Vec<String>,
    pub elements: Vec<Element>,
}

impl Ply {
    pub fn element(&self, name: &str) -> Option<&Element> {
        self.elements.iter().find(|e| e.name == name)
    }

    pub fn read(path: &Path) -> Result<Ply> {
        let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
        Ply::parse(path, &bytes)
    }

    /// Parse PLY bytes; `path` only names the file in errors.
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Ply> {
        let (header_end, header) = split_header(path, bytes)?;
        let mut format = None;
        let mut comments = Vec::new();
        let mut elements: Vec<Element> = Vec::new();
        for (i, raw) in header.lines().enumerate() {
            let line_no = i + 1;
            let line = raw.trim_end_matches('\r');
            let mut toks = line.split_whitespace();
            let err = |m: String| BopError::Line {
                path: path.to_path_buf(),
                line: line_no,
                message: m,
            };
            match toks.next() {
                None => {}
                Some("ply") if line_no == 1 => {}
                Some("format") => {
                    format = Some(match toks.next() {
                        Some("ascii") => Format::Ascii,
                        Some("binary_little_endian") => Format::BinaryLittleEndian,
                        Some("binary_big_endian") => Format::BinaryBigEndian,
                        other => {
                            return Err(err(format!(
                                "unknown format {other:?}; expected ascii, binary_little_endian or binary_big_endian"
                            )));
                        }
                    })
                }
                Some("comment") => comments.push(line["comment".len()..].trim().to_string()),
                Some("obj_info") => comments.push(line.to_string()),
                Some("element") => {
                    let name = toks
                        .next()
                        .ok_or_else(|| err("element without a name".into()))?;
                    let count: usize =
                        toks.next().and_then(|c| c.parse().ok()).ok_or_else(|| {
                            err(format!("element {name}: expected a non-negative count"))
                        })?;
                    elements.push(Element::new(name, count));
                }
                Some("property") => {
                    let el = elements
                        .last_mut()
                        .ok_or_else(|| err("property before any element".into()))?;
                    let t = toks.next().unwrap_or("");
                    let ty = if t == "list" {
                        let c = toks.next().unwrap_or("");
                        let it = toks.next().unwrap_or("");
                        let count = ScalarType::parse(c)
                            .ok_or_else(|| err(format!("unknown list count type {c:?}")))?;
                        if count.is_float() {
                            return Err(err(format!(
                                "list count type must be an integer, got {c}"
                            )));
                        }
                        let item = ScalarType::parse(it)
                            .ok_or_else(|| err(format!("unknown list item type {it:?}")))?;
                        PropertyType::List { count, item }
                    } else {
                        PropertyType::Scalar(
                            ScalarType::parse(t)
                                .ok_or_else(|| err(format!("unknown property type {t:?}")))?,
                        )
                    };
                    let name = toks
                        .next()
                        .ok_or_else(|| err("property without a name".into()))?;
                    let data = match &ty {
                        PropertyType::Scalar(s) if s.is_float() && *s == ScalarType::F32 => {
                            Column::F32(Vec::with_capacity(el.count.min(bytes.len())))
                        }
                        PropertyType::Scalar(ScalarType::F64) => {
                            Column::F64(Vec::with_capacity(el.count.min(bytes.len())))
                        }
                        PropertyType::Scalar(_) => {
                            Column::Int(Vec::with_capacity(el.count.min(bytes.len())))
                        }
                        PropertyType::List { .. } => Column::List {
                            offsets: vec![0],
                            values: Vec::new(),
                        },
                    };
                    el.properties.push(Property {
                        name: name.to_string(),
                        ty,
                        data,
                    });
                }
                Some("end_header") => break,
                Some(other) => {
                    return Err(err(format!("unexpected header keyword {other:?}")));
                }
            }
        }
        let format =
            format.ok_or_else(|| BopError::invalid(path, "PLY header has no format line"))?;
        let body = &bytes[header_end..];
        if format != Format::Ascii {
            check_binary_sizes(path, body.len(), &elements)?;
        }
        match format {
            Format::Ascii => read_ascii(path, header.lines().count(), body, &mut elements)?,
            _ => read_binary(path, format == Format::BinaryBigEndian, body, &mut elements)?,
        }
        Ok(Ply {
            format,
            comments,
            elements,
        })
    }

    /// Serialise. Property types are written with their classic names (`float`, `uchar`, ...).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let fmt = match self.format {
            Format::Ascii => "ascii",
            Format::BinaryLittleEndian => "binary_little_endian",
            Format::BinaryBigEndian => "binary_big_endian",
        };
        out.extend_from_slice(format!("ply\nformat {fmt} 1.0\n").as_bytes());
        for c in &self.comments {
            out.extend_from_slice(format!("comment {c}\n").as_bytes());
        }
        for el in &self.elements {
            out.extend_from_slice(format!("element {} {}\n", el.name, el.count).as_bytes());
            for p in &el.properties {
                let line = match &p.ty {
                    PropertyType::Scalar(s) => format!("property {} {}\n", s.name(), p.name),
                    PropertyType::List { count, item } => {
                        format!(
                            "property list {} {} {}\n",
                            count.name(),
                            item.name(),
                            p.name
                        )
                    }
                };
                out.extend_from_slice(line.as_bytes());
            }
        }
        out.extend_from_slice(b"end_header\n");
        for el in &self.elements {
            for row in 0..el.count {
                for (pi, p) in el.properties.iter().enumerate() {
                    match (&p.ty, &p.data) {
                        (PropertyType::Scalar(s), col) => {
                            let v = scalar_at(col, row);
                            if self.format == Format::Ascii && pi > 0 {
                                out.push(b' ');
                            }
                            write_value(&mut out, self.format, *s, v);
                        }
                        (PropertyType::List { count, item }, Column::List { offsets, values }) => {
                            let vals = &values[offsets[row]..offsets[row + 1]];
                            if self.format == Format::Ascii && pi > 0 {
                                out.push(b' ');
                            }
                            write_value(&mut out, self.format, *count, Value::I(vals.len() as i64));
                            for v in vals {
                                if self.format == Format::Ascii {
                                    out.push(b' ');
                                }
                                let val = if item.is_float() {
                                    Value::F(*v)
                                } else {
                                    Value::I(*v as i64)
                                };
                                write_value(&mut out, self.format, *item, val);
                            }
                        }
                        _ => unreachable!("list property with scalar data"),
                    }
                }
                if self.format == Format::Ascii {
                    out.push(b'\n');
                }
            }
        }
        out
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        x0_core::fsutil::atomic_write(path, &self.to_bytes()).map_err(|e| BopError::io(path, e))
    }
}

#[derive(Clone, Copy)]
enum Value {
    I(i64),
    F(f64),
}

fn scalar_at(col: &Column, row: usize) -> Value {
    match col {
        Column::F32(v) => Value::F(v[row] as f64),
        Column::F64(v) => Value::F(v[row]),
        Column::Int(v) => Value::I(v[row]),
        Column::List { .. } => unreachable!(),
    }
}

fn write_value(out: &mut Vec<u8>, format: Format, ty: ScalarType, v: Value) {
    if format == Format::Ascii {
        let s = match (v, ty) {
            (Value::F(f), ScalarType::F32) => format!("{:?}", f as f32),
            (Value::F(f), ScalarType::F64) => format!("{f:?}"),
            (Value::F(f), _) => format!("{}", f as i64),
            (Value::I(i), ScalarType::F32 | ScalarType::F64) => format!("{i}"),
            (Value::I(i), _) => format!("{i}"),
        };
        out.extend_from_slice(s.as_bytes());
        return;
    }
    let be = format == Format::BinaryBigEndian;
    let f = match v {
        Value::F(f) => f,
        Value::I(i) => i as f64,
    };
    let i = match v {
        Value::F(f) => f as i64,
        Value::I(i) => i,
    };
    macro_rules! put {
        ($x:expr) => {
            if be {
                out.extend_from_slice(&$x.to_be_bytes())
            } else {
                out.extend_from_slice(&$x.to_le_bytes())
            }
        };
    }
    match ty {
        ScalarType::I8 => put!(i as i8),
        ScalarType::U8 => put!(i as u8),
        ScalarType::I16 => put!(i as i16),
        ScalarType::U16 => put!(i as u16),
        ScalarType::I32 => put!(i as i32),
        ScalarType::U32 => put!(i as u32),
        ScalarType::F32 => put!(f as f32),
        ScalarType::F64 => put!(f),
    }
}

/// Find `end_header\n` and return the body offset and the header text.
fn split_header<'a>(path: &Path, bytes: &'a [u8]) -> Result<(usize, &'a str)> {
    if !bytes.starts_with(b"ply") {
        return Err(BopError::invalid(
            path,
            "not a PLY file: expected the first line to be `ply`",
        ));
    }
    let needle = b"end_header";
    let pos = bytes
        .windows(needle.len())
        .position(|w| w == needle)
        .ok_or_else(|| BopError::invalid(path, "PLY header has no `end_header` line"))?;
    let mut end = pos + needle.len();
    if bytes.get(end) == Some(&b'\r') {
        end += 1;
    }
    if bytes.get(end) == Some(&b'\n') {
        end += 1;
    }
    let header = std::str::from_utf8(&bytes[..pos + needle.len()])
        .map_err(|_| BopError::invalid(path, "PLY header is not valid UTF-8"))?;
    Ok((end, header))
}

/// Refuse a binary body shorter than its elements' counts need (each row at least its scalars
/// and its lists' lengths), before reading a row: a header may claim any count.
fn check_binary_sizes(path: &Path, body_len: usize, elements: &[Element]) -> Result<()> {
    let mut need = 0u128;
    for el in elements {
        let row: u128 = el
            .properties
            .iter()
            .map(|p| match p.ty {
                PropertyType::Scalar(s) => s.size() as u128,
                PropertyType::List { count, .. } => count.size() as u128,
            })
            .sum();
        need += row * el.count as u128;
        if need > body_len as u128 {
            return Err(BopError::invalid(
                path,
                format!(
                    "header claims `element {} {}` ({row} bytes a row at least), but the binary \
                     body has only {body_len} bytes; the file is truncated or its header is wrong",
                    el.name, el.count
                ),
            ));
        }
    }
    Ok(())
}

fn read_binary(path: &Path, be: bool, body: &[u8], elements: &mut [Element]) -> Result<()> {
    let mut pos = 0usize;
    for el in elements.iter_mut() {
        for row in 0..el.count {
            for p in el.properties.iter_mut() {
                let truncated = || {
                    BopError::invalid(
                        path,
                        format!(
                            "file ends inside element `{}` row {row} property `{}` (truncated binary body)",
                            el.name, p.name
                        ),
                    )
                };
                match (&p.ty, &mut p.data) {
                    (PropertyType::Scalar(s), col) => {
                        let v = read_bin(body, &mut pos, *s, be).ok_or_else(truncated)?;
                        push_scalar(col, v);
                    }
                    (PropertyType::List { count, item }, Column::List { offsets, values }) => {
                        let n = match read_bin(body, &mut pos, *count, be).ok_or_else(truncated)? {
                            Value::I(n) if n >= 0 => n as usize,
                            _ => {
                                return Err(BopError::invalid(
                                    path,
                                    format!(
                                        "element `{}` row {row}: negative list length",
                                        el.name
                                    ),
                                ));
                            }
                        };
                        for _ in 0..n {
                            let v = read_bin(body, &mut pos, *item, be).ok_or_else(truncated)?;
                            values.push(match v {
                                Value::I(i) => i as f64,
                                Value::F(f) => f,
                            });
                        }
                        offsets.push(values.len());
                    }
                    _ => unreachable!(),
                }
            }
        }
    }
    Ok(())
}

fn push_scalar(col: &mut Column, v: Value) {
    match (col, v) {
        (Column::F32(c), Value::F(f)) => c.push(f as f32),
        (Column::F64(c), Value::F(f)) => c.push(f),
        (Column::Int(c), Value::I(i)) => c.push(i),
        (Column::F32(c), Value::I(i)) => c.push(i as f32),
        (Column::F64(c), Value::I(i)) => c.push(i as f64),
        (Column::Int(c), Value::F(f)) => c.push(f as i64),
        (Column::List { .. }, _) => unreachable!(),
    }
}

fn read_bin(body: &[u8], pos: &mut usize, ty: ScalarType, be: bool) -> Option<Value> {
    let n = ty.size();
    let b = body.get(*pos..*pos + n)?;
    *pos += n;
    macro_rules! get {
        ($t:ty) => {{
            let arr: [u8; std::mem::size_of::<$t>()] = b.try_into().ok()?;
            if be {
                <$t>::from_be_bytes(arr)
            } else {
                <$t>::from_le_bytes(arr)
            }
        }};
    }
    Some(match ty {
        ScalarType::I8 => Value::I(get!(i8) as i64),
        ScalarType::U8 => Value::I(get!(u8) as i64),
        ScalarType::I16 => Value::I(get!(i16) as i64),
        ScalarType::U16 => Value::I(get!(u16) as i64),
        ScalarType::I32 => Value::I(get!(i32) as i64),
        ScalarType::U32 => Value::I(get!(u32) as i64),
        ScalarType::F32 => Value::F(get!(f32) as f64),
        ScalarType::F64 => Value::F(get!(f64)),
    })
}

struct AsciiTokens<'a> {
    iter: Box<dyn Iterator<Item = (usize, &'a str)> + 'a>,
    last_line: usize,
}

impl<'a> AsciiTokens<'a> {
    fn next(
        &mut self,
        path: &Path,
        element: &str,
        row: usize,
        prop: &str,
        what: &str,
    ) -> Result<(usize, &'a str)> {
        match self.iter.next() {
            Some((line, tok)) => {
                self.last_line = line;
                Ok((line, tok))
            }
            None => Err(BopError::Line {
                path: path.to_path_buf(),
                line: self.last_line + 1,
                message: format!(
                    "file ends inside element `{element}` row {row}: expected {what} for property `{prop}`"
                ),
            }),
        }
    }
}

fn parse_ascii_value(
    path: &Path,
    line: usize,
    tok: &str,
    ty: ScalarType,
    element: &str,
    prop: &str,
) -> Result<Value> {
    let bad = || BopError::Line {
        path: path.to_path_buf(),
        line,
        message: format!(
            "element `{element}` property `{prop}`: expected a {} value, got {tok:?}",
            ty.name()
        ),
    };
    if ty.is_float() {
        tok.parse::<f64>().map(Value::F).map_err(|_| bad())
    } else {
        tok.parse::<i64>().map(Value::I).map_err(|_| bad())
    }
}

fn read_ascii(
    path: &Path,
    header_lines: usize,
    body: &[u8],
    elements: &mut [Element],
) -> Result<()> {
    let text = std::str::from_utf8(body)
        .map_err(|_| BopError::invalid(path, "ASCII PLY body is not valid UTF-8"))?;
    // Tokens with their line numbers (1-based, counting the header).
    let mut toks =
        AsciiTokens {
            iter: Box::new(text.lines().enumerate().flat_map(move |(i, l)| {
                l.split_whitespace().map(move |t| (i + header_lines + 1, t))
            })),
            last_line: header_lines,
        };
    for el in elements.iter_mut() {
        let el_name = el.name.clone();
        for row in 0..el.count {
            for p in el.properties.iter_mut() {
                match p.ty.clone() {
                    PropertyType::Scalar(s) => {
                        let (line, tok) = toks.next(path, &el_name, row, &p.name, "a value")?;
                        let v = parse_ascii_value(path, line, tok, s, &el_name, &p.name)?;
                        push_scalar(&mut p.data, v);
                    }
                    PropertyType::List { count, item } => {
                        let (line, tok) =
                            toks.next(path, &el_name, row, &p.name, "a list length")?;
                        let n = match parse_ascii_value(path, line, tok, count, &el_name, &p.name)?
                        {
                            Value::I(n) if n >= 0 => n as usize,
                            _ => {
                                return Err(BopError::Line {
                                    path: path.to_path_buf(),
                                    line,
                                    message: "negative list length".into(),
                                });
                            }
                        };
                        // At most one value per body byte, whatever the length claims.
                        let mut vals = Vec::with_capacity(n.min(text.len()));
                        for _ in 0..n {
                            let (line, tok) =
                                toks.next(path, &el_name, row, &p.name, "a list item")?;
                            vals.push(
                                match parse_ascii_value(path, line, tok, item, &el_name, &p.name)? {
                                    Value::I(i) => i as f64,
                                    Value::F(f) => f,
                                },
                            );
                        }
                        if let Column::List { offsets, values } = &mut p.data {
                            values.extend(vals);
                            offsets.push(values.len());
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(format: Format) -> Ply {
        let mut v = Element::new("vertex", 3);
        v.push_scalar("x", ScalarType::F32, Column::F32(vec![0.0, 1.5, -2.25]));
        v.push_scalar("y", ScalarType::F64, Column::F64(vec![0.1, 0.2, 0.3]));
        v.push_scalar("red", ScalarType::U8, Column::Int(vec![0, 128, 255]));
        v.push_scalar("id", ScalarType::I32, Column::Int(vec![-7, 0, 70000]));
        let mut f = Element::new("face", 2);
        f.push_list(
            "vertex_indices",
            ScalarType::U8,
            ScalarType::I32,
            &[&[0.0, 1.0, 2.0], &[2.0, 1.0, 0.0]],
        );
        Ply {
            format,
            comments: vec!["TextureFile tex.png".into()],
            elements: vec![v, f],
        }
    }

    #[test]
    fn round_trip_all_formats() {
        for fmt in [
            Format::Ascii,
            Format::BinaryLittleEndian,
            Format::BinaryBigEndian,
        ] {
            let ply = sample(fmt);
            let bytes = ply.to_bytes();
            let back = Ply::parse(Path::new("t.ply"), &bytes).unwrap();
            assert_eq!(back, ply, "{fmt:?}");
        }
    }

    #[test]
    fn truncated_binary_is_an_error() {
        let bytes = sample(Format::BinaryLittleEndian).to_bytes();
        let err = Ply::parse(Path::new("t.ply"), &bytes[..bytes.len() - 3]).unwrap_err();
        assert!(err.to_string().contains("truncated"), "{err}");
    }

    #[test]
    fn bad_ascii_value_names_line() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\nabc\n";
        let err = Ply::parse(Path::new("t.ply"), text.as_bytes()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("line 6") && msg.contains("\"abc\""), "{msg}");
    }

    #[test]
    fn sized_type_names_are_accepted() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float32 x\nproperty uint8 r\nend_header\n1.5 3\n";
        let ply = Ply::parse(Path::new("t.ply"), text.as_bytes()).unwrap();
        let v = ply.element("vertex").unwrap();
        assert_eq!(v.property("x").unwrap().data, Column::F32(vec![1.5]));
        assert_eq!(v.property("r").unwrap().data, Column::Int(vec![3]));
    }
}
