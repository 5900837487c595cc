//! PLY reader: `ascii`, `binary_little_endian` and `binary_big_endian` 1.0, vertex positions
//! only. Written here because the `ply-rs` crate is unmaintained since 2020, and all that is
//! needed is a header parser and a way to step over the elements before `vertex`.

use super::{FormatError, Scalar, capacity, clip, is_finite, next_line, parse_f64, tokens};

const PLY: &str = "PLY";

fn malformed(detail: impl Into<String>) -> FormatError {
    FormatError::malformed(PLY, detail)
}

enum Property {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

struct Element {
    name: String,
    count: u64,
    props: Vec<(String, Property)>,
}

/// The body encoding named by the `format` line.
enum Encoding {
    Ascii,
    Binary { big_endian: bool },
}

fn scalar_type(name: &str) -> Option<Scalar> {
    Some(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

fn property_type(name: &str) -> Result<Scalar, FormatError> {
    scalar_type(name).ok_or_else(|| malformed(format!("unknown property type `{}`", clip(name))))
}

/// Parses the header; returns its encoding, its elements and where the body starts.
fn header(bytes: &[u8]) -> Result<(Encoding, Vec<Element>, usize), FormatError> {
    let mut pos = 0;
    if next_line(bytes, &mut pos) != Some(b"ply") {
        return Err(malformed("missing `ply` first line"));
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let line = next_line(bytes, &mut pos)
            .ok_or_else(|| FormatError::truncated(PLY, "header has no end_header line"))?;
        // Comments are free text that need not be UTF-8.
        let first = line.split(u8::is_ascii_whitespace).next();
        if first == Some(b"comment") || first == Some(b"obj_info") {
            continue;
        }
        let line = std::str::from_utf8(line).map_err(|_| malformed("header is not text"))?;
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        match words[..] {
            ["end_header"] => break,
            [] => {}
            ["format", name, version] => {
                if version != "1.0" {
                    let detail = format!("format version {} is not supported", clip(version));
                    return Err(FormatError::unsupported(PLY, detail));
                }
                encoding = Some(match name {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::Binary { big_endian: false },
                    "binary_big_endian" => Encoding::Binary { big_endian: true },
                    _ => {
                        let detail = format!("format {} is not supported", clip(name));
                        return Err(FormatError::unsupported(PLY, detail));
                    }
                });
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_owned(),
                count: count.parse().map_err(|_| {
                    malformed(format!(
                        "element {}: bad count `{}`",
                        clip(name),
                        clip(count)
                    ))
                })?,
                props: Vec::new(),
            }),
            ["property", ..] => {
                let property = match words[1..] {
                    ["list", count, item, name] => {
                        let count = property_type(count)?;
                        if matches!(count, Scalar::F32 | Scalar::F64) {
                            let detail = format!("list {} has a floating-point count", clip(name));
                            return Err(malformed(detail));
                        }
                        (
                            name,
                            Property::List {
                                count,
                                item: property_type(item)?,
                            },
                        )
                    }
                    [ty, name] => (name, Property::Scalar(property_type(ty)?)),
                    _ => return Err(malformed(format!("bad property line `{}`", clip(line)))),
                };
                let element = elements
                    .last_mut()
                    .ok_or_else(|| malformed("property line before any element line"))?;
                element.props.push((property.0.to_owned(), property.1));
            }
            _ => return Err(malformed(format!("bad header line `{}`", clip(line)))),
        }
    }
    let encoding = encoding.ok_or_else(|| malformed("header has no format line"))?;
    Ok((encoding, elements, pos))
}

/// Why a body stopped yielding values.
enum Stop {
    End,
    Bad(String),
}

/// A PLY body, ASCII or binary, read value by value.
trait Source {
    fn value(&mut self, ty: Scalar) -> Result<f64, Stop>;
    fn skip(&mut self, ty: Scalar, n: u64) -> Result<(), Stop>;
}

struct Ascii<I>(I);

impl<'a, I: Iterator<Item = &'a [u8]>> Source for Ascii<I> {
    fn value(&mut self, _: Scalar) -> Result<f64, Stop> {
        let token = self.0.next().ok_or(Stop::End)?;
        parse_f64(token).map_err(Stop::Bad)
    }

    fn skip(&mut self, _: Scalar, n: u64) -> Result<(), Stop> {
        for _ in 0..n {
            self.0.next().ok_or(Stop::End)?;
        }
        Ok(())
    }
}

struct Binary<'a> {
    bytes: &'a [u8],
    big_endian: bool,
}

impl Source for Binary<'_> {
    fn value(&mut self, ty: Scalar) -> Result<f64, Stop> {
        let v = ty.decode(self.bytes, self.big_endian).ok_or(Stop::End)?;
        self.bytes = &self.bytes[ty.size()..];
        Ok(v)
    }

    fn skip(&mut self, ty: Scalar, n: u64) -> Result<(), Stop> {
        let len = usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_mul(ty.size()));
        self.bytes = len.and_then(|len| self.bytes.get(len..)).ok_or(Stop::End)?;
        Ok(())
    }
}

fn skip_property(src: &mut impl Source, property: &Property) -> Result<(), Stop> {
    match *property {
        Property::Scalar(ty) => src.skip(ty, 1),
        Property::List { count, item } => {
            let n = src.value(count)?;
            if n < 0.0 || n.fract() != 0.0 {
                return Err(Stop::Bad(format!("bad list count {n}")));
            }
            // `as` saturates; a count beyond the data fails in `skip` all the same.
            src.skip(item, n as u64)
        }
    }
}

/// Skips the elements `before` the vertex element, then reads it. `slots[i]` is the
/// coordinate (0, 1, 2) vertex property `i` holds, if any.
fn points(
    mut src: impl Source,
    before: &[Element],
    vertex: &Element,
    slots: &[Option<usize>],
    capacity: usize,
) -> Result<Vec<[f64; 3]>, FormatError> {
    let stop = |s, element: &Element, record: u64| match s {
        Stop::End => FormatError::truncated(
            PLY,
            format!(
                "data ends in {} {} of {}",
                element.name,
                record + 1,
                element.count
            ),
        ),
        Stop::Bad(what) => malformed(format!("{what} in {} {}", element.name, record + 1)),
    };
    // An element without properties takes no bytes, however large its count.
    for element in before.iter().filter(|e| !e.props.is_empty()) {
        for record in 0..element.count {
            for (_, property) in &element.props {
                skip_property(&mut src, property).map_err(|s| stop(s, element, record))?;
            }
        }
    }
    let mut out = Vec::with_capacity(capacity);
    for record in 0..vertex.count {
        let mut p = [0.0; 3];
        for ((_, property), slot) in vertex.props.iter().zip(slots) {
            let read = match (property, slot) {
                (Property::Scalar(ty), Some(axis)) => src.value(*ty).map(|v| p[*axis] = v),
                _ => skip_property(&mut src, property),
            };
            read.map_err(|s| stop(s, vertex, record))?;
        }
        if is_finite(&p) {
            out.push(p);
        }
    }
    Ok(out)
}

/// Reads the `vertex` element's x, y, z. Elements after it are not read, so e.g. a face list
/// cut short after complete vertices still yields the points. More than `max_points` vertices
/// are refused before any is read.
pub(super) fn read(bytes: &[u8], max_points: usize) -> Result<Vec<[f64; 3]>, FormatError> {
    let (encoding, elements, body) = header(bytes)?;
    let v = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| malformed("no vertex element"))?;
    let vertex = &elements[v];
    FormatError::check_count(PLY, vertex.count, max_points)?;
    let mut slots = vec![None; vertex.props.len()];
    for (axis, name) in ["x", "y", "z"].into_iter().enumerate() {
        let i = vertex
            .props
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| malformed(format!("property {name} missing from vertex element")))?;
        if let Property::List { .. } = vertex.props[i].1 {
            return Err(malformed(format!("vertex property {name} is a list")));
        }
        slots[i] = Some(axis);
    }
    let body = &bytes[body..];
    let before = &elements[..v];
    match encoding {
        Encoding::Ascii => {
            // Each ASCII value takes at least a digit and a separator.
            let cap = capacity(vertex.count, body.len(), 2 * vertex.props.len());
            points(Ascii(tokens(body)), before, vertex, &slots, cap)
        }
        Encoding::Binary { big_endian } => {
            let min_bytes = vertex.props.iter().map(|(_, p)| match p {
                Property::Scalar(ty) | Property::List { count: ty, .. } => ty.size(),
            });
            let cap = capacity(vertex.count, body.len(), min_bytes.sum());
            let src = Binary {
                bytes: body,
                big_endian,
            };
            points(src, before, vertex, &slots, cap)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::FormatError;
    use super::super::tests::read_points;

    /// Encodes `value` as PLY type `ty` in the given byte order.
    fn bin(ty: &str, value: f64, big: bool) -> Vec<u8> {
        macro_rules! enc {
            ($t:ty) => {{
                let v = value as $t;
                if big {
                    v.to_be_bytes().to_vec()
                } else {
                    v.to_le_bytes().to_vec()
                }
            }};
        }
        match ty {
            "uchar" => enc!(u8),
            "short" => enc!(i16),
            "int" => enc!(i32),
            "float" => enc!(f32),
            "double" => enc!(f64),
            _ => unreachable!("test type {ty}"),
        }
    }

    const POINTS: [[f64; 3]; 3] = [[1.0, 2.0, 3.0], [-4.5, 5.25, -6.0], [7.0, f64::NAN, 9.0]];

    /// A PLY with a face element before and after the vertex element, an extra vertex
    /// property between y and z, and x as a double, y as a float, z as a short.
    fn sample(format: &str) -> Vec<u8> {
        let header = format!(
            "ply\r\nformat {format} 1.0\r\ncomment made by a test\nobj_info none\n\
             element face 2\nproperty list uchar int vertex_indices\nproperty uchar flags\n\
             element vertex 3\nproperty double x\nproperty float y\nproperty int confidence\n\
             property short z\nproperty uchar red\n\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        );
        let mut out = header.into_bytes();
        let faces_before = [vec![0.0, 1.0, 2.0], vec![2.0, 1.0, 0.0, 1.0]];
        let rows = POINTS
            .iter()
            .map(|p| [p[0], p[1], 42.0, if p[2].is_nan() { 9.0 } else { p[2] }]);
        if format == "ascii" {
            for f in &faces_before {
                let items: Vec<String> = f.iter().map(|v| v.to_string()).collect();
                out.extend(format!("{} {} 7\n", f.len(), items.join(" ")).bytes());
            }
            for r in rows {
                out.extend(format!("{} {} {} {} 200\n", r[0], r[1], r[2], r[3]).bytes());
            }
            out.extend(b"3 0 1 2\n");
        } else {
            let big = format == "binary_big_endian";
            for f in &faces_before {
                out.extend(bin("uchar", f.len() as f64, big));
                f.iter().for_each(|&v| out.extend(bin("int", v, big)));
                out.extend(bin("uchar", 7.0, big));
            }
            for r in rows {
                out.extend(bin("double", r[0], big));
                out.extend(bin("float", r[1], big));
                out.extend(bin("int", r[2], big));
                out.extend(bin("short", r[3], big));
                out.extend(bin("uchar", 200.0, big));
            }
            out.extend(bin("uchar", 3.0, big));
            [0.0, 1.0, 2.0]
                .iter()
                .for_each(|&v| out.extend(bin("int", v, big)));
        }
        out
    }

    #[test]
    fn reads_all_three_encodings() {
        for format in ["ascii", "binary_little_endian", "binary_big_endian"] {
            let points = read_points(&sample(format), None).unwrap();
            // The third point has a NaN y and is dropped.
            assert_eq!(points, POINTS[..2], "{format}");
        }
    }

    #[test]
    fn comments_need_not_be_utf8() {
        let latin1 = b"ply\nformat ascii 1.0\ncomment \xe9t\xe9\nelement vertex 1\n\
                       property float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
        assert_eq!(read_points(latin1, None).unwrap(), [[1.0, 2.0, 3.0]]);
    }

    #[test]
    fn reads_all_type_aliases() {
        let types = [
            "char", "uint8", "int16", "ushort", "int32", "uint", "float32", "float64",
        ];
        for ty in types {
            let text = format!(
                "ply\nformat ascii 1.0\nelement vertex 1\nproperty {ty} x\n\
                 property {ty} y\nproperty {ty} z\nend_header\n1 2 3\n"
            );
            assert_eq!(
                read_points(text.as_bytes(), None).unwrap(),
                [[1.0, 2.0, 3.0]]
            );
        }
    }

    fn error(bytes: &[u8]) -> String {
        read_points(bytes, None).unwrap_err().to_string()
    }

    #[test]
    fn reports_missing_parts() {
        let no_vertex = b"ply\nformat ascii 1.0\nelement face 0\nend_header\n";
        assert_eq!(error(no_vertex), "PLY: no vertex element");
        let no_x = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nend_header\n";
        assert_eq!(error(no_x), "PLY: property x missing from vertex element");
        let no_end = b"ply\nformat ascii 1.0\nelement vertex 1\n";
        assert_eq!(error(no_end), "PLY: header has no end_header line");
        let binary = b"ply\nformat binary_middle_endian 1.0\nend_header\n";
        assert!(matches!(
            read_points(binary, None),
            Err(FormatError::Unsupported { .. })
        ));
        let bad = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                    property float z\nend_header\n1 zwei 3\n";
        assert_eq!(error(bad), "PLY: bad number `zwei` in vertex 1");
    }

    #[test]
    fn truncated_bodies_are_errors() {
        for format in ["ascii", "binary_little_endian", "binary_big_endian"] {
            let full = sample(format);
            // Cut among the vertices.
            let header_len = full.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
            let cut = header_len + (full.len() - header_len) * 3 / 5;
            let err = read_points(&full[..cut], None).unwrap_err();
            assert!(
                matches!(err, FormatError::Truncated { .. }),
                "{format}: {err}"
            );
        }
    }

    #[test]
    fn more_vertices_than_the_limit_are_refused_before_any_is_read() {
        // One byte per coordinate: the body holds 11 times more points than 32-byte points
        // would; the count alone decides.
        let header = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\n\
                      property uchar x\nproperty uchar y\nproperty uchar z\nend_header\n";
        let bytes = [header.as_bytes(), &[7; 3000]].concat();
        assert_eq!(super::read(&bytes, 1000).unwrap().len(), 1000);
        let err = super::read(&bytes, 999).unwrap_err();
        assert!(
            matches!(
                err,
                FormatError::TooManyPoints {
                    declared: 1000,
                    limit: 999,
                    ..
                }
            ),
            "{err}"
        );
        // A count beyond usize is refused the same way, not as a truncation.
        let huge = header.replace("vertex 1000", "vertex 99999999999999999999");
        assert!(super::read(huge.as_bytes(), 999).is_err());
    }

    #[test]
    fn huge_counts_do_not_allocate() {
        for format in ["ascii", "binary_little_endian"] {
            let text = format!(
                "ply\nformat {format} 1.0\nelement junk 1000000000000\nelement face 1000000000000\n\
                 property list uchar int vertex_indices\nelement vertex 1000000000000\n\
                 property float x\nproperty float y\nproperty float z\nend_header\n"
            );
            let err = read_points(format!("{text}0 0 0 0\n").as_bytes(), None).unwrap_err();
            assert!(err.to_string().contains("data ends in"), "{err}");
        }
    }
}
