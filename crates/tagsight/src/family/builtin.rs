//! The built-in families: the data files embedded in the library, each parsed on first use.

use super::{parse, Family};
use crate::error::{invalid, Result};
use std::sync::OnceLock;

macro_rules! families {
    ($($name:literal),* $(,)?) => {
        [$(($name, include_str!(concat!("../../data/families/", $name, ".txt")))),*]
    };
}

/// (canonical name, data file), in the order [`names`] lists them.
const DATA: [(&str, &str); 25] = families![
    "course",
    "tag36h11",
    "tag25h9",
    "tag16h5",
    "tagcircle21h7",
    "tagstandard41h12",
    "tagstandard52h13",
    "aruco_4x4_50",
    "aruco_4x4_100",
    "aruco_4x4_250",
    "aruco_4x4_1000",
    "aruco_5x5_50",
    "aruco_5x5_100",
    "aruco_5x5_250",
    "aruco_5x5_1000",
    "aruco_6x6_50",
    "aruco_6x6_100",
    "aruco_6x6_250",
    "aruco_6x6_1000",
    "aruco_7x7_50",
    "aruco_7x7_100",
    "aruco_7x7_250",
    "aruco_7x7_1000",
    "aruco_original",
    "aruco_mip_36h12",
];

static PARSED: [OnceLock<Family>; DATA.len()] = [const { OnceLock::new() }; DATA.len()];
static ALIASES: OnceLock<Vec<(String, usize)>> = OnceLock::new();

/// The canonical names of the built-in families: the course tag, AprilTag 3's, then OpenCV's ArUco
/// dictionaries.
pub fn names() -> Vec<&'static str> {
    DATA.iter().map(|d| d.0).collect()
}

/// Every (lower-case) name and alias, with the index of its family: read off the files' headers
/// without parsing their codes.
fn aliases() -> &'static [(String, usize)] {
    ALIASES.get_or_init(|| {
        let mut out = Vec::new();
        for (k, (name, text)) in DATA.iter().enumerate() {
            out.push((name.to_string(), k));
            let line = text.lines().find_map(|l| l.strip_prefix("aliases:")).unwrap_or("");
            out.extend(line.split_whitespace().map(|a| (a.to_lowercase(), k)));
        }
        out
    })
}

/// The built-in family `k` (index into [`names`]).
pub(crate) fn builtin(k: usize) -> &'static Family {
    PARSED[k].get_or_init(|| {
        let (name, text) = DATA[k];
        // The embedded files are checked by the tests: a failure here is a build defect.
        let fam = parse(text, &format!("data/families/{name}.txt")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(fam.name, name, "data/families/{name}.txt names itself {}", fam.name);
        fam
    })
}

/// The built-in family called `name`, case-insensitively: its canonical name ("tag36h11",
/// "aruco_4x4_50", "tagcircle21h7") or an alias (OpenCV's "DICT_4X4_50", "DICT_APRILTAG_36h11";
/// "4x4_50"; AprilTag's spelling "tagCircle21h7"). An unknown name is an error listing the known ones.
pub fn lookup(name: &str) -> Result<&'static Family> {
    let key = name.trim().to_lowercase();
    match aliases().iter().find(|a| a.0 == key) {
        Some(&(_, k)) => Ok(builtin(k)),
        None => invalid(format!(
            "unknown marker family '{}'; known families: {} (OpenCV's names such as DICT_4X4_50 or \
             DICT_APRILTAG_36h11 work too)",
            name.trim(),
            names().join(", ")
        )),
    }
}
