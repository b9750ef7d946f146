//! Plain-text point lists: one point per line, whitespace- or comma-separated.

use super::{CloudError, Input, PointSink};

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let bytes = input.read_all()?;
    let bad_line = |line: usize, reason: String| CloudError::BadLine {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut sink = PointSink::default();
    for (index, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let number = index + 1;
        let text = std::str::from_utf8(raw)
            .map_err(|_| bad_line(number, "not valid UTF-8 text".to_owned()))?;
        let text = if index == 0 {
            text.trim_start_matches('\u{feff}')
        } else {
            text
        };
        let line = text.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("//") {
            continue;
        }
        let mut columns = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|t| !t.is_empty());
        let mut xyz = [0.0f64; 3];
        for (axis, value) in ["x", "y", "z"].iter().zip(xyz.iter_mut()) {
            let token = columns.next().ok_or_else(|| {
                bad_line(
                    number,
                    format!("expected at least 3 numeric columns (x y z), found no {axis} column"),
                )
            })?;
            *value = token.parse::<f64>().map_err(|_| {
                bad_line(number, format!("{axis} column {token:?} is not a number"))
            })?;
        }
        sink.push_f64(xyz);
    }
    Ok(sink)
}
