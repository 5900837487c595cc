//! NPY reader for [N, 3] float32/float64 arrays, and a float32 writer.
//!
//! Parsed here rather than with `npyz`: on untrusted input npyz allocates the header length a
//! file states before reading it, panics (in builds with overflow checks) on a shape whose
//! product overflows u64, and quotes the whole header in its errors. The header of a plain
//! array is a three-key Python dict, small enough to parse with the checks this needs. Writing is
//! a fixed header and raw little-endian floats, which cannot fail, whereas npyz's writer returns
//! an `io::Result` that would have to be unwrapped. The tests check both directions against npyz.

use super::{FormatError, Scalar, clip, is_finite};

const NPY: &str = "NPY";

fn malformed(detail: impl Into<String>) -> FormatError {
    FormatError::malformed(NPY, detail)
}

/// A cursor over the header dict: `{'descr': '<f4', 'fortran_order': False, 'shape': (5, 3), }`.
struct Lexer<'a> {
    text: &'a [u8],
    pos: usize,
}

impl<'a> Lexer<'a> {
    fn peek(&mut self) -> Option<u8> {
        while self.text.get(self.pos).is_some_and(u8::is_ascii_whitespace) {
            self.pos += 1;
        }
        self.text.get(self.pos).copied()
    }

    fn eat(&mut self, c: u8) -> bool {
        let found = self.peek() == Some(c);
        self.pos += usize::from(found);
        found
    }

    fn expect(&mut self, c: u8) -> Result<(), FormatError> {
        match self.eat(c) {
            true => Ok(()),
            false => Err(self.error(&format!("`{}`", char::from(c)))),
        }
    }

    fn error(&self, expected: &str) -> FormatError {
        malformed(format!("header: expected {expected} at byte {}", self.pos))
    }

    /// A quoted string without escapes, which dtype strings and the three keys never need.
    fn string(&mut self) -> Result<&'a str, FormatError> {
        let quote = self
            .peek()
            .filter(|&q| q == b'\'' || q == b'"')
            .ok_or_else(|| self.error("a string"))?;
        let rest = &self.text[self.pos + 1..];
        let len = rest
            .iter()
            .position(|&b| b == quote)
            .ok_or_else(|| self.error("a closing quote"))?;
        self.pos += len + 2;
        std::str::from_utf8(&rest[..len]).map_err(|_| malformed("header is not text"))
    }

    /// A run of letters and digits: `True`, `False` or an integer.
    fn word(&mut self) -> &'a [u8] {
        self.peek();
        let start = self.pos;
        while self
            .text
            .get(self.pos)
            .is_some_and(u8::is_ascii_alphanumeric)
        {
            self.pos += 1;
        }
        &self.text[start..self.pos]
    }

    fn shape(&mut self) -> Result<Vec<u64>, FormatError> {
        self.expect(b'(')?;
        let mut shape = Vec::new();
        while !self.eat(b')') {
            let word = self.word();
            // Python 2 wrote long integers with an `L` suffix.
            let digits = word.strip_suffix(b"L").unwrap_or(word);
            let dim = std::str::from_utf8(digits)
                .ok()
                .and_then(|d| d.parse().ok());
            shape.push(dim.ok_or_else(|| self.error("a dimension"))?);
            if !self.eat(b',') {
                self.expect(b')')?;
                break;
            }
        }
        Ok(shape)
    }
}

struct Header<'a> {
    descr: &'a str,
    fortran_order: bool,
    shape: Vec<u64>,
}

fn header(text: &[u8]) -> Result<Header<'_>, FormatError> {
    let mut lx = Lexer { text, pos: 0 };
    let (mut descr, mut fortran_order, mut shape) = (None, None, None);
    lx.expect(b'{')?;
    while !lx.eat(b'}') {
        let key = lx.string()?;
        lx.expect(b':')?;
        match key {
            "descr" if lx.peek() == Some(b'[') => {
                return Err(FormatError::unsupported(
                    NPY,
                    "structured dtypes are not supported",
                ));
            }
            "descr" => descr = Some(lx.string()?),
            "fortran_order" => {
                fortran_order = Some(match lx.word() {
                    b"True" => true,
                    b"False" => false,
                    _ => return Err(lx.error("True or False")),
                })
            }
            "shape" => shape = Some(lx.shape()?),
            _ => return Err(malformed(format!("unknown header key '{}'", clip(key)))),
        }
        if !lx.eat(b',') {
            lx.expect(b'}')?;
            break;
        }
    }
    let missing = |key| malformed(format!("header has no '{key}'"));
    Ok(Header {
        descr: descr.ok_or_else(|| missing("descr"))?,
        fortran_order: fortran_order.ok_or_else(|| missing("fortran_order"))?,
        shape: shape.ok_or_else(|| missing("shape"))?,
    })
}

/// Reads a 2-D [N, 3] float32 or float64 array (either byte order, C or Fortran order); more
/// than `max_points` rows are refused from the header.
pub(super) fn read(bytes: &[u8], max_points: usize) -> Result<Vec<[f64; 3]>, FormatError> {
    let rest = bytes
        .strip_prefix(b"\x93NUMPY")
        .ok_or_else(|| malformed("no \\x93NUMPY magic"))?;
    let short = || FormatError::truncated(NPY, "file ends inside the header");
    let (&[major, _], rest) = rest.split_first_chunk::<2>().ok_or_else(short)?;
    let (len, rest) = match major {
        1 => rest
            .split_first_chunk()
            .map(|(l, r)| (u16::from_le_bytes(*l).into(), r)),
        2 | 3 => rest
            .split_first_chunk()
            .map(|(l, r)| (u32::from_le_bytes(*l) as usize, r)),
        _ => {
            let detail = format!("format version {major} is not supported");
            return Err(FormatError::unsupported(NPY, detail));
        }
    }
    .ok_or_else(short)?;
    let (text, data) = rest.split_at_checked(len).ok_or_else(short)?;
    let h = header(text)?;

    let dtype = match h.descr {
        "<f4" => Dtype::F32Le,
        ">f4" => Dtype::F32Be,
        "<f8" => Dtype::F64Le,
        ">f8" => Dtype::F64Be,
        other => {
            let detail = format!("dtype {} is not float32 or float64", clip(other));
            return Err(FormatError::unsupported(NPY, detail));
        }
    };
    let n = match h.shape[..] {
        [n, 3] => n,
        _ if h.shape.len() > 8 => {
            let detail = format!("a {}-dimensional array is not [N, 3]", h.shape.len());
            return Err(FormatError::unsupported(NPY, detail));
        }
        _ => {
            let detail = format!("shape {:?} is not [N, 3] (x, y, z per row)", h.shape);
            return Err(FormatError::unsupported(NPY, detail));
        }
    };
    FormatError::check_count(NPY, n, max_points)?;
    let size = match dtype {
        Dtype::F32Le | Dtype::F32Be => Scalar::F32.size(),
        Dtype::F64Le | Dtype::F64Be => Scalar::F64.size(),
    };
    let need = u128::from(n) * 3 * size as u128;
    let cut = || {
        let detail = format!(
            "data ends early: a [{n}, 3] {} array needs {need} bytes, {} are left",
            h.descr,
            data.len()
        );
        FormatError::truncated(NPY, detail)
    };
    let n = usize::try_from(n)
        .ok()
        .filter(|_| need <= data.len() as u128)
        .ok_or_else(cut)?;
    let data = &data[..n * 3 * size];
    let fortran = h.fortran_order;
    Ok(match dtype {
        Dtype::F32Le => points(data, n, fortran, |b| f32::from_le_bytes(b).into()),
        Dtype::F32Be => points(data, n, fortran, |b| f32::from_be_bytes(b).into()),
        Dtype::F64Le => points(data, n, fortran, f64::from_le_bytes),
        Dtype::F64Be => points(data, n, fortran, f64::from_be_bytes),
    })
}

/// The dtypes an NPY scan may hold.
enum Dtype {
    F32Le,
    F32Be,
    F64Le,
    F64Be,
}

/// The finite rows of an [n, 3] array of `S`-byte values, `data` exactly its bytes, C order
/// (rows one after the other) or Fortran's (columns), each value by `value`: one decoder for
/// the whole array rather than a choice of type and byte order for each value.
fn points<const S: usize>(
    data: &[u8],
    n: usize,
    fortran: bool,
    value: impl Fn([u8; S]) -> f64,
) -> Vec<[f64; 3]> {
    let at = |k: usize| {
        let bytes = data[k * S..(k + 1) * S].try_into().expect("S bytes");
        value(bytes)
    };
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let p = if fortran {
            [at(i), at(n + i), at(2 * n + i)]
        } else {
            [at(3 * i), at(3 * i + 1), at(3 * i + 2)]
        };
        if is_finite(&p) {
            out.push(p);
        }
    }
    out
}

/// Writes a version 1.0 NPY: magic, header padded with spaces to a 64-byte boundary as NumPy
/// does, then the values.
pub(super) fn write_f32(rows: usize, cols: usize, data: &[f32]) -> Vec<u8> {
    assert_eq!(
        rows.checked_mul(cols),
        Some(data.len()),
        "write_npy_f32: data is not {rows} x {cols}"
    );
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    let header_len = (10 + dict.len() + 1).next_multiple_of(64) - 10;
    let mut out = Vec::with_capacity(10 + header_len + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    // Two integers of at most 20 digits keep the header far below u16::MAX.
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(10 + header_len - 1, b' ');
    out.push(b'\n');
    out.extend(data.iter().flat_map(|v| v.to_le_bytes()));
    out
}

#[cfg(test)]
mod tests {
    use super::super::tests::read_points;
    use super::super::{FormatError, write_npy_f32};
    use npyz::{DType, Order, Serialize, TypeStr, WriterBuilder};

    /// An NPY of `values` (in storage order) written by npyz with the given dtype and order.
    fn npyz_file<T: Serialize + Copy>(
        descr: &str,
        shape: &[u64],
        order: Order,
        values: &[T],
    ) -> Vec<u8> {
        let dtype = DType::new_scalar(descr.parse::<TypeStr>().unwrap());
        let mut out = Vec::new();
        let options = npyz::WriteOptions::new()
            .dtype(dtype)
            .shape(shape)
            .order(order);
        let mut writer = options.writer(&mut out).begin_nd().unwrap();
        writer.extend(values.iter().copied()).unwrap();
        writer.finish().unwrap();
        out
    }

    /// `npyz_file` for float32 or float64 by `descr`.
    fn npyz_float(descr: &str, shape: &[u64], order: Order, values: &[f64]) -> Vec<u8> {
        match descr.ends_with('4') {
            true => npyz_file(
                descr,
                shape,
                order,
                &values.iter().map(|&v| v as f32).collect::<Vec<_>>(),
            ),
            false => npyz_file(descr, shape, order, values),
        }
    }

    const POINTS: [[f64; 3]; 3] = [
        [1.0, 2.0, 3.0],
        [-4.5, f64::INFINITY, 6.0],
        [7.0, 8.0, -9.25],
    ];

    #[test]
    fn reads_npyz_files() {
        let c: Vec<f64> = POINTS.concat();
        let fortran: Vec<f64> = (0..3)
            .flat_map(|c| POINTS.iter().map(move |p| p[c]))
            .collect();
        for (descr, order, values) in [
            ("<f4", Order::C, &c),
            ("<f8", Order::C, &c),
            (">f4", Order::C, &c),
            (">f8", Order::C, &c),
            ("<f8", Order::Fortran, &fortran),
        ] {
            let bytes = npyz_float(descr, &[3, 3], order, values);
            let points = read_points(&bytes, None).unwrap();
            assert_eq!(points, [POINTS[0], POINTS[2]], "{descr} {order:?}");
        }
    }

    #[test]
    fn npyz_reads_what_we_write() {
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        let bytes = write_npy_f32(2, 6, &data);
        assert_eq!(
            (bytes.len() - 4 * data.len()) % 64,
            0,
            "data is 64-byte aligned"
        );
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!((file.shape(), file.order()), (&[2, 6][..], Order::C));
        assert_eq!(file.into_vec::<f32>().unwrap(), data);
        assert_eq!(write_npy_f32(0, 6, &[]).len() % 64, 0);
    }

    fn error(bytes: &[u8]) -> String {
        read_points(bytes, None).unwrap_err().to_string()
    }

    #[test]
    fn refuses_other_arrays() {
        assert_eq!(
            error(&npyz_float("<f4", &[5, 4], Order::C, &[0.0; 20])),
            "NPY: shape [5, 4] is not [N, 3] (x, y, z per row)"
        );
        assert_eq!(
            error(&npyz_float("<f8", &[6], Order::C, &[0.0; 6])),
            "NPY: shape [6] is not [N, 3] (x, y, z per row)"
        );
        assert_eq!(
            error(&npyz_file("<i4", &[2, 3], Order::C, &[0i32; 6])),
            "NPY: dtype <i4 is not float32 or float64"
        );
    }

    /// A hand-made v2 NPY with the given header dict and data.
    fn v2(dict: &str, data: &[u8]) -> Vec<u8> {
        let len = (dict.len() as u32).to_le_bytes();
        [&b"\x93NUMPY\x02\x00"[..], &len, dict.as_bytes(), data].concat()
    }

    #[test]
    fn truncated_and_hostile_files_are_errors() {
        let full = npyz_float("<f4", &[3, 3], Order::C, &POINTS.concat());
        let cut = read_points(&full[..full.len() - 1], None).unwrap_err();
        assert!(matches!(cut, FormatError::Truncated { .. }), "{cut}");
        let over = super::read(&full, 2).unwrap_err();
        assert!(
            matches!(
                over,
                FormatError::TooManyPoints {
                    declared: 3,
                    limit: 2,
                    ..
                }
            ),
            "{over}"
        );
        assert!(super::read(&full, 3).is_ok());
        let header = read_points(&full[..20], None).unwrap_err();
        assert!(matches!(header, FormatError::Truncated { .. }), "{header}");
        // A header length of 4 GiB in a tiny file.
        let huge_header = b"\x93NUMPY\x02\x00\xff\xff\xff\xff{";
        assert!(matches!(
            read_points(huge_header, None),
            Err(FormatError::Truncated { .. })
        ));
        let huge = v2(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 3), }",
            &[0; 24],
        );
        assert!(matches!(
            read_points(&huge, None),
            Err(FormatError::Truncated { .. })
        ));
        let overflow = v2(
            "{'descr': '<f8', 'fortran_order': True, 'shape': (8589934592, 8589934592), }",
            &[],
        );
        assert!(error(&overflow).starts_with("NPY: shape [8589934592, 8589934592]"));
        let too_big = v2(
            "{'descr': '<f8', 'fortran_order': True, 'shape': (99999999999999999999999, 3), }",
            &[],
        );
        assert!(error(&too_big).starts_with("NPY: header: expected a dimension"));
        let py2 = v2(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (1L, 3L), }",
            &[0; 12],
        );
        assert_eq!(read_points(&py2, None).unwrap(), [[0.0; 3]]);
        let structured = v2(
            "{'descr': [('x', '<f4')], 'fortran_order': False, 'shape': (1,), }",
            &[],
        );
        assert!(matches!(
            read_points(&structured, None),
            Err(FormatError::Unsupported { .. })
        ));
        let nested = v2(&format!("{{'descr': {}", "(".repeat(100_000)), &[]);
        assert!(matches!(
            read_points(&nested, None),
            Err(FormatError::Malformed { .. })
        ));
    }
}
