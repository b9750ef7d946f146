//! PLY reading through `ply-rs-bw`: the `vertex` element's scalar `x`, `y`, `z`.

use std::io::BufReader;

use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{Encoding, Property, PropertyAccess, PropertyAccessResult, PropertyType};

use super::{CloudError, CloudFormat, Input, PointSink};

const FORMAT: CloudFormat = CloudFormat::Ply;

/// One vertex; only the coordinates are kept.
#[derive(Debug, Default)]
struct Vertex {
    xyz: [f64; 3],
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Self::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let slot = match name {
            "x" => &mut self.xyz[0],
            "y" => &mut self.xyz[1],
            "z" => &mut self.xyz[2],
            _ => return PropertyAccessResult::Ignored,
        };
        match scalar_to_f64(&property) {
            Some(v) => {
                *slot = v;
                PropertyAccessResult::Set
            }
            None => PropertyAccessResult::UnsupportedType,
        }
    }
}

/// An element other than `vertex`, read only to get past it.
#[derive(Debug)]
struct Skipped;

impl PropertyAccess for Skipped {
    fn new() -> Self {
        Skipped
    }
}

fn scalar_to_f64(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => f64::from(v),
        Property::UChar(v) => f64::from(v),
        Property::Short(v) => f64::from(v),
        Property::UShort(v) => f64::from(v),
        Property::Int(v) => f64::from(v),
        Property::UInt(v) => f64::from(v),
        Property::Float(v) => f64::from(v),
        Property::Double(v) => v,
        _ => return None,
    })
}

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let malformed =
        |e: ply_rs_bw::parser::ParseError| CloudError::malformed(path, FORMAT, e.to_string());
    let mut reader = Reader::new(BufReader::new(input.file));
    let vertex_parser = Parser::<Vertex>::new();
    let header = vertex_parser.read_header(&mut reader).map_err(malformed)?;

    let vertex_def = header
        .elements
        .get("vertex")
        .ok_or_else(|| CloudError::malformed(path, FORMAT, "no `vertex` element in the header"))?;
    for axis in ["x", "y", "z"] {
        match vertex_def.properties.get(axis).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(_)) => {}
            Some(PropertyType::List(..)) => {
                return Err(CloudError::unsupported(
                    path,
                    FORMAT,
                    format!("vertex property `{axis}` is a list, expected a scalar"),
                ));
            }
            None => {
                return Err(CloudError::malformed(
                    path,
                    FORMAT,
                    format!("vertex element has no `{axis}` property"),
                ));
            }
        }
    }

    // Elements are stored in header order: skip those before `vertex`, stop after it.
    let skip_parser = Parser::<Skipped>::new();
    for (name, element) in &header.elements {
        if name == "vertex" {
            let vertices = vertex_parser
                .read_payload_for_element(&mut reader, element, &header)
                .map_err(malformed)?;
            let mut sink = PointSink::with_capacity(vertices.len());
            for v in vertices {
                sink.push_f64(v.xyz);
            }
            return Ok(sink);
        }
        if element.properties.is_empty() && header.encoding != Encoding::Ascii {
            // Zero bytes per element in binary: nothing to read, however large the count.
            continue;
        }
        skip_parser
            .read_payload_for_element(&mut reader, element, &header)
            .map_err(malformed)?;
    }
    Err(CloudError::malformed(
        path,
        FORMAT,
        "no `vertex` element in the header",
    ))
}
