//! A corpus of malformed inputs, each with the outcome it must have: the run refused with
//! an error naming the file, the record and the field; the image's objects ended with the
//! scene's error (naming the file); or the object ended with a reason. Every case runs
//! `la3d label` on a small synthetic dataset broken in one way. `la3d label` is the service
//! embedded (a coordinator on loopback, workers in process), so a refused COCO file is the
//! service's own answer to `POST /v1/datasets` (`bad_dataset`, 400), checked as such, and
//! the artifact cases go through the workers' jobs. No case may crash or hang a process,
//! and the other image's object always gets its answer.
//!
//! The model servers' wrong answers have their own cases in `crates/models/tests/remote.rs`
//! (`wrong_answers_are_named_by_output_and_field`, the segmentation and binary cases).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

/// What a case must end in.
enum Expect {
    /// `la3d label` exits non-zero and its error holds every string.
    Refused(&'static [&'static str]),
    /// Refused by `la3d label` before it submits anything (the service's own refusal of
    /// the same input is in `services/coordinator/tests/api.rs`).
    RefusedFirst(&'static [&'static str]),
    /// Annotation 1 ends without a box, with this code, its detail holding every string.
    Object(&'static str, &'static [&'static str]),
    /// Every object of image 1 ends `scene_failed`, the detail holding every string.
    Scene(&'static [&'static str]),
    /// The input is odd but fine: annotation 1 gets its box.
    Labelled,
}

type Mutation = Box<dyn Fn(&Path)>;

struct Case {
    name: String,
    mutate: Mutation,
    expect: Expect,
}

fn case(name: &str, expect: Expect, mutate: impl Fn(&Path) + 'static) -> Case {
    Case {
        name: name.to_string(),
        mutate: Box::new(mutate),
        expect,
    }
}

fn coco(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("instances.json")).unwrap()).unwrap()
}

fn write_coco(dir: &Path, v: &Value) {
    std::fs::write(dir.join("instances.json"), serde_json::to_vec(v).unwrap()).unwrap();
}

/// A case editing the COCO JSON.
fn edit(name: &str, expect: Expect, f: impl Fn(&mut Value) + 'static) -> Case {
    case(name, expect, move |dir| {
        let mut v = coco(dir);
        f(&mut v);
        write_coco(dir, &v);
    })
}

/// A case writing raw bytes as the COCO file.
fn raw_coco(name: &str, expect: Expect, bytes: &'static [u8]) -> Case {
    case(name, expect, move |dir| {
        std::fs::write(dir.join("instances.json"), bytes).unwrap()
    })
}

fn objects(dir: &Path) -> PathBuf {
    dir.join("artifacts/000001/objects")
}

fn write_file(path: PathBuf, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
}

fn npy_header(descr: &str, fortran: bool, shape: &str) -> Vec<u8> {
    let mut h = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    while (h.len() + 11) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out
}

fn glb_of(scale: f64) -> Vec<u8> {
    la3d_geometry::mesh::mesh_to_glb(&la3d_geometry::mesh::box_mesh(la3d_geometry::Vector3::new(
        scale, scale, scale,
    )))
}

fn corpus() -> Vec<Case> {
    use Expect::*;
    let mut cases = vec![
        // The COCO file as a whole.
        raw_coco("not JSON", Refused(&["instances.json"]), b"{\"images\": [}"),
        raw_coco("empty file", Refused(&["instances.json"]), b""),
        raw_coco("a JSON list", Refused(&["instances.json"]), b"[1, 2, 3]"),
        raw_coco("a JSON string", Refused(&["instances.json"]), b"\"coco\""),
        raw_coco(
            "truncated",
            Refused(&["instances.json"]),
            b"{\"images\": [{\"id\": 1, \"file_na",
        ),
        raw_coco(
            "UTF-16",
            Refused(&["instances.json"]),
            b"\xff\xfe{\x00}\x00",
        ),
        raw_coco(
            "trailing garbage",
            Refused(&["instances.json"]),
            b"{\"images\": [], \"categories\": [], \"annotations\": []} x",
        ),
        raw_coco(
            "a number beyond f64",
            Refused(&["instances.json"]),
            b"{\"images\": [{\"id\": 1e400}]}",
        ),
        edit("no images", Refused(&["images"]), |v| {
            v.as_object_mut().unwrap().remove("images");
        }),
        edit("no categories", Refused(&["categories"]), |v| {
            v.as_object_mut().unwrap().remove("categories");
        }),
        edit("no annotations", Refused(&["annotations"]), |v| {
            v.as_object_mut().unwrap().remove("annotations");
        }),
        edit("empty annotations", Refused(&["annotations"]), |v| {
            v["annotations"] = json!([])
        }),
        edit("images not a list", Refused(&["images"]), |v| {
            v["images"] = json!({"1": {}})
        }),
        case("nested 100,000 deep", Refused(&["instances.json"]), |dir| {
            // Built as text: a serde_json::Value this deep would overflow the test's own stack.
            let mut text = String::from("{\"info\": ");
            text.push_str(&"[".repeat(100_000));
            text.push_str(&"]".repeat(100_000));
            text.push_str(", \"images\": [], \"categories\": [], \"annotations\": []}");
            std::fs::write(dir.join("instances.json"), text).unwrap();
        }),
        case(
            "COCO file a FIFO",
            RefusedFirst(&["instances.json", "not a regular file"]),
            |dir| {
                std::fs::remove_file(dir.join("instances.json")).unwrap();
                let made = Command::new("mkfifo")
                    .arg(dir.join("instances.json"))
                    .status();
                assert!(made.is_ok_and(|s| s.success()), "mkfifo");
            },
        ),
        // Images.
        edit("image id a string", Refused(&["id"]), |v| {
            v["images"][0]["id"] = json!("1")
        }),
        edit("image id negative", Refused(&["id"]), |v| {
            v["images"][0]["id"] = json!(-1)
        }),
        edit(
            "image id beyond 2^53",
            Refused(&["image 18446744073709551615", "`id`", "2^53"]),
            |v| {
                v["images"][0]["id"] = json!(u64::MAX);
                for a in v["annotations"].as_array_mut().unwrap() {
                    if a["image_id"] == 1 {
                        a["image_id"] = json!(u64::MAX);
                    }
                }
            },
        ),
        edit(
            "duplicate image id",
            Refused(&["image 1", "duplicate"]),
            |v| {
                let first = v["images"][0].clone();
                v["images"].as_array_mut().unwrap().push(first);
            },
        ),
        edit("image width zero", Refused(&["image 1", "width"]), |v| {
            v["images"][0]["width"] = json!(0)
        }),
        edit("image width missing", Refused(&["width"]), |v| {
            v["images"][0].as_object_mut().unwrap().remove("width");
        }),
        edit("image height a float", Refused(&["height"]), |v| {
            v["images"][0]["height"] = json!(427.5)
        }),
        edit(
            "image of 400 megapixels",
            Refused(&["image 1", "width", "2^28"]),
            |v| {
                v["images"][0]["width"] = json!(20_000);
                v["images"][0]["height"] = json!(20_000);
            },
        ),
        edit("image height beyond 32 bits", Refused(&["height"]), |v| {
            v["images"][0]["height"] = json!(1u64 << 33)
        }),
        edit("image file_name missing", Refused(&["file_name"]), |v| {
            v["images"][0].as_object_mut().unwrap().remove("file_name");
        }),
        edit(
            "file_name absolute",
            Scene(&["passwd", "cam_params.json"]),
            |v| v["images"][0]["file_name"] = json!("/etc/passwd"),
        ),
        edit(
            "file_name climbing out",
            Scene(&["passwd", "cam_params.json"]),
            |v| v["images"][0]["file_name"] = json!("../../../etc/passwd"),
        ),
        edit("file_name a URL", Scene(&["cam_params.json"]), |v| {
            v["images"][0]["file_name"] = json!("http://example.com/a.jpg")
        }),
        edit(
            "image size unlike the file",
            Refused(&["annotation 1", "segmentation.size", "image 1"]),
            |v| v["images"][0]["width"] = json!(641),
        ),
        // Categories.
        edit(
            "duplicate category id",
            Refused(&["duplicate category id"]),
            |v| {
                let first = v["categories"][0].clone();
                v["categories"].as_array_mut().unwrap().push(first);
            },
        ),
        edit("category without a name", Refused(&["name"]), |v| {
            v["categories"][0].as_object_mut().unwrap().remove("name");
        }),
        edit("category id a string", Refused(&["id"]), |v| {
            v["categories"][0]["id"] = json!("62")
        }),
        edit(
            "category unknown to COCO3D",
            Object("unknown_category", &["bicycle-ish"]),
            |v| {
                let id = v["annotations"][0]["category_id"].clone();
                for c in v["categories"].as_array_mut().unwrap() {
                    if c["id"] == id {
                        c["name"] = json!("bicycle-ish");
                    }
                }
            },
        ),
        // Annotations.
        edit(
            "annotation id duplicated",
            Refused(&["annotation 1", "duplicate"]),
            |v| {
                v["annotations"][1]["id"] = json!(1);
            },
        ),
        edit(
            "annotation id beyond 2^53",
            Refused(&["`id`", "2^53"]),
            |v| v["annotations"][0]["id"] = json!(u64::MAX),
        ),
        edit("annotation id negative", Refused(&["id"]), |v| {
            v["annotations"][0]["id"] = json!(-5)
        }),
        edit(
            "annotation of no image",
            Refused(&["annotation 1", "image_id", "no image"]),
            |v| v["annotations"][0]["image_id"] = json!(99),
        ),
        edit(
            "annotation of no category",
            Refused(&["annotation 1", "category_id"]),
            |v| v["annotations"][0]["category_id"] = json!(999),
        ),
        edit(
            "bbox of three numbers",
            Refused(&["annotation 1", "bbox"]),
            |v| v["annotations"][0]["bbox"] = json!([1, 2, 3]),
        ),
        edit("bbox of text", Refused(&["bbox"]), |v| {
            v["annotations"][0]["bbox"] = json!(["a", "b", "c", "d"])
        }),
        edit(
            "bbox negative width",
            Refused(&["annotation 1", "bbox", "negative"]),
            |v| v["annotations"][0]["bbox"] = json!([10, 10, -5, 5]),
        ),
        edit("bbox missing", Refused(&["bbox"]), |v| {
            v["annotations"][0].as_object_mut().unwrap().remove("bbox");
        }),
        edit("segmentation missing", Object("no_mask", &[]), |v| {
            v["annotations"][0]
                .as_object_mut()
                .unwrap()
                .remove("segmentation");
        }),
        edit(
            "segmentation a number",
            Refused(&["annotation 1", "segmentation"]),
            |v| v["annotations"][0]["segmentation"] = json!(7),
        ),
        edit(
            "polygon of odd length",
            Refused(&["annotation 1", "segmentation"]),
            |v| v["annotations"][0]["segmentation"] = json!([[1, 2, 3, 4, 5, 6, 7]]),
        ),
        edit(
            "polygon of two points",
            Refused(&["annotation 1", "segmentation"]),
            |v| v["annotations"][0]["segmentation"] = json!([[1, 2, 3, 4]]),
        ),
        edit("polygon with text", Refused(&["segmentation"]), |v| {
            v["annotations"][0]["segmentation"] = json!([[1, 2, "x", 4, 5, 6]])
        }),
        edit(
            "RLE of another size",
            Refused(&["annotation 1", "segmentation"]),
            |v| v["annotations"][0]["segmentation"]["size"] = json!([10, 10]),
        ),
        edit(
            "RLE counts of a bad character",
            Object("bad_mask", &["below ASCII"]),
            |v| v["annotations"][0]["segmentation"]["counts"] = json!("\u{1}\u{2}\u{3}"),
        ),
        edit(
            "RLE counts not summing to the image",
            Object("bad_mask", &["273280"]),
            |v| {
                v["annotations"][0]["segmentation"] = json!({"size": [427, 640], "counts": [5, 10]})
            },
        ),
        edit("RLE counts negative", Refused(&["segmentation"]), |v| {
            v["annotations"][0]["segmentation"] = json!({"size": [427, 640], "counts": [-5, 10]})
        }),
        edit("RLE without size", Refused(&["segmentation"]), |v| {
            v["annotations"][0]["segmentation"] = json!({"counts": [5, 10]})
        }),
        edit("empty mask", Object("too_short", &[]), |v| {
            v["annotations"][0]["segmentation"] = json!({"size": [427, 640], "counts": [427 * 640]})
        }),
        edit("iscrowd set", Object("crowd", &[]), |v| {
            v["annotations"][0]["iscrowd"] = json!(1)
        }),
        edit("area of text", Refused(&["area"]), |v| {
            v["annotations"][0]["area"] = json!("big")
        }),
        edit("unknown fields everywhere", Labelled, |v| {
            v["images"][0]["flickr_url"] = json!("x");
            v["annotations"][0]["extra"] = json!({"a": 1});
            v["licenses"] = json!([{"id": 1}]);
        }),
        // The image file: a run from artifacts reads no pixels, so a broken image file
        // leaves its boxes alone (and a FIFO is never opened); runs with models refuse
        // these in the pipeline's tests (`only_regular_files_are_read`).
        case("image file missing", Labelled, |dir| {
            std::fs::remove_file(dir.join("images/000001.jpg")).unwrap()
        }),
        case("image file empty", Labelled, |dir| {
            write_file(dir.join("images/000001.jpg"), b"")
        }),
        case("image file not an image", Labelled, |dir| {
            write_file(dir.join("images/000001.jpg"), b"GIF89a not really")
        }),
        case("image file truncated", Labelled, |dir| {
            let bytes = std::fs::read(dir.join("images/000001.jpg")).unwrap();
            write_file(dir.join("images/000001.jpg"), &bytes[..bytes.len() / 3]);
        }),
        case("image a folder", Labelled, |dir| {
            std::fs::remove_file(dir.join("images/000001.jpg")).unwrap();
            std::fs::create_dir(dir.join("images/000001.jpg")).unwrap();
        }),
        case("image a FIFO", Labelled, |dir| {
            std::fs::remove_file(dir.join("images/000001.jpg")).unwrap();
            let made = Command::new("mkfifo")
                .arg(dir.join("images/000001.jpg"))
                .status();
            assert!(made.is_ok_and(|s| s.success()), "mkfifo");
        }),
        // cam_params.json.
        case("cam_params missing", Scene(&["cam_params.json"]), |dir| {
            std::fs::remove_file(dir.join("artifacts/000001/cam_params.json")).unwrap()
        }),
        case("cam_params not JSON", Scene(&["cam_params.json"]), |dir| {
            write_file(dir.join("artifacts/000001/cam_params.json"), b"K = 1")
        }),
        case(
            "cam_params K of two rows",
            Scene(&["cam_params.json", "`K`"]),
            |dir| {
                write_file(
                    dir.join("artifacts/000001/cam_params.json"),
                    br#"{"K": [[1, 0, 0], [0, 1, 0]], "W": 640, "H": 427}"#,
                )
            },
        ),
        case(
            "cam_params W beyond 32 bits",
            Scene(&["cam_params.json", "`W`"]),
            |dir| {
                write_file(
                dir.join("artifacts/000001/cam_params.json"),
                br#"{"K": [[500, 0, 320], [0, 500, 213], [0, 0, 1]], "W": 4294967936, "H": 427}"#,
            )
            },
        ),
        case(
            "cam_params H missing",
            Scene(&["cam_params.json", "`H`"]),
            |dir| {
                write_file(
                    dir.join("artifacts/000001/cam_params.json"),
                    br#"{"K": [[500, 0, 320], [0, 500, 213], [0, 0, 1]], "W": 640}"#,
                )
            },
        ),
        case(
            "cam_params zero focal",
            Scene(&["cam_params.json"]),
            |dir| {
                write_file(
                    dir.join("artifacts/000001/cam_params.json"),
                    br#"{"K": [[0, 0, 320], [0, 0, 213], [0, 0, 1]], "W": 640, "H": 427}"#,
                )
            },
        ),
        case(
            "cam_params of another size",
            Scene(&["cam_params.json", "`W`", "640x427"]),
            |dir| {
                write_file(
                    dir.join("artifacts/000001/cam_params.json"),
                    br#"{"K": [[500, 0, 320], [0, 500, 213], [0, 0, 1]], "W": 100, "H": 100}"#,
                )
            },
        ),
        case(
            "cam_params a FIFO",
            Scene(&["cam_params.json", "not a regular file"]),
            |dir| {
                let path = dir.join("artifacts/000001/cam_params.json");
                std::fs::remove_file(&path).unwrap();
                let made = Command::new("mkfifo").arg(&path).status();
                assert!(made.is_ok_and(|s| s.success()), "mkfifo");
            },
        ),
    ];
    // Depth files, each of relative and metric depth broken the same ways.
    // Depth files: the aligned depth the scene reads first, then relative and metric depth
    // (read when there is no aligned depth), each broken the same ways.
    static ALIGNED: [&str; 2] = ["depth_map.npy", "shape"];
    static RELATIVE: [&str; 2] = ["relative_depth.npy", "shape"];
    static METRIC: [&str; 2] = ["metric_depth.npy", "shape"];
    for (file, words, without_aligned) in [
        ("depth_map.npy", &ALIGNED, false),
        ("relative_depth.npy", &RELATIVE, true),
        ("metric_depth.npy", &METRIC, true),
    ] {
        let named: &'static [&'static str] = &words[..1];
        let path = move |dir: &Path| {
            if without_aligned {
                let _ = std::fs::remove_file(dir.join("artifacts/000001/depth_map.npy"));
            }
            dir.join("artifacts/000001").join(file)
        };
        cases.push(case(&format!("{file} not NPY"), Scene(named), move |dir| {
            write_file(path(dir), b"PK\x03\x04 zip")
        }));
        cases.push(case(
            &format!("{file} header only"),
            Scene(named),
            move |dir| write_file(path(dir), &npy_header("<f4", false, "(427, 640)")),
        ));
        cases.push(case(
            &format!("{file} of another shape"),
            Scene(&words[..]),
            move |dir| {
                let mut b = npy_header("<f4", false, "(2, 2)");
                b.extend_from_slice(&[0u8; 16]);
                write_file(path(dir), &b);
            },
        ));
        cases.push(case(&format!("{file} of text"), Scene(named), move |dir| {
            let mut b = npy_header("<U8", false, "(427, 640)");
            b.extend_from_slice(&[b'a'; 64]);
            write_file(path(dir), &b);
        }));
        cases.push(case(
            &format!("{file} shape overflowing"),
            Scene(named),
            move |dir| {
                let mut b = npy_header("<f4", true, "(4294967296, 4294967296, 4294967296)");
                b.extend_from_slice(&[0u8; 16]);
                write_file(path(dir), &b);
            },
        ));
        cases.push(case(&format!("{file} a FIFO"), Scene(named), move |dir| {
            let p = path(dir);
            std::fs::remove_file(&p).unwrap();
            let made = Command::new("mkfifo").arg(&p).status();
            assert!(made.is_ok_and(|s| s.success()), "mkfifo");
        }));
    }
    // The object's mesh.
    let mesh = |dir: &Path| objects(dir).join("1.glb");
    cases.extend([
        case("mesh missing", Object("no_mesh", &["1.glb"]), move |dir| std::fs::remove_file(mesh(dir)).unwrap()),
        case("mesh empty", Object("mesh_invalid", &["1.glb"]), move |dir| write_file(mesh(dir), b"")),
        case("mesh not glTF", Object("mesh_invalid", &["1.glb"]), move |dir| write_file(mesh(dir), b"solid cube\nendsolid")),
        case("mesh truncated", Object("mesh_invalid", &["1.glb"]), move |dir| {
            let b = std::fs::read(mesh(dir)).unwrap();
            write_file(mesh(dir), &b[..b.len() / 2]);
        }),
        case("mesh vertices at 1e38", Object("mesh_invalid", &["1.glb", "beyond"]), move |dir| {
            write_file(mesh(dir), &glb_of(1e38))
        }),
        case("mesh of one point", Object("mesh_invalid", &["1.glb", "extent"]), move |dir| write_file(mesh(dir), &glb_of(0.0))),
        case("mesh glTF naming /etc/passwd", Object("mesh_invalid", &["1.gltf"]), move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            write_file(
                objects(dir).join("1.gltf"),
                br#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "/etc/passwd", "byteLength": 10}]}"#,
            );
        }),
        case("mesh glTF naming a sibling folder", Object("mesh_invalid", &["1.gltf", ".."]), move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            write_file(
                objects(dir).join("1.gltf"),
                br#"{"asset": {"version": "2.0"}, "buffers": [{"uri": "../../000002/cam_params.json", "byteLength": 10}]}"#,
            );
        }),
        case("mesh OBJ of garbage", Object("mesh_invalid", &["1.obj"]), move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            write_file(objects(dir).join("1.obj"), b"v 1 2\nf 1 2 3 4 5\nq q q");
        }),
        case("mesh OBJ index out of range", Object("mesh_invalid", &["1.obj"]), move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            write_file(objects(dir).join("1.obj"), b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
        }),
        case("mesh OBJ with an MTL outside", Labelled, move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            write_file(objects(dir).join("1.obj"), b"mtllib /etc/passwd\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
        }),
        case("mesh a FIFO", Object("mesh_invalid", &["1.glb", "not a regular file"]), move |dir| {
            std::fs::remove_file(mesh(dir)).unwrap();
            let made = Command::new("mkfifo").arg(mesh(dir)).status();
            assert!(made.is_ok_and(|s| s.success()), "mkfifo");
        }),
    ]);
    // Matches and elevation files.
    let matches = |dir: &Path| objects(dir).join("1.matches.npy");
    let elevation = |dir: &Path| objects(dir).join("1.elevation.json");
    cases.extend([
        case(
            "matches not NPY",
            Object("artifact_invalid", &["1.matches.npy"]),
            move |dir| write_file(matches(dir), b"nope"),
        ),
        case(
            "matches header corrupt",
            Object("artifact_invalid", &["1.matches.npy"]),
            move |dir| {
                let mut b = std::fs::read(matches(dir)).unwrap();
                b[12] = b'!';
                write_file(matches(dir), &b);
            },
        ),
        case(
            "matches of four columns",
            Object("artifact_invalid", &["1.matches.npy", "[N, 5]"]),
            move |dir| {
                let mut b = npy_header("<f8", false, "(2, 4)");
                b.extend_from_slice(&[0u8; 64]);
                write_file(matches(dir), &b);
            },
        ),
        case(
            "matches with NaN",
            Object("artifact_invalid", &["1.matches.npy", "not a number"]),
            move |dir| {
                let mut b = npy_header("<f8", false, "(1, 5)");
                for v in [1.0f64, f64::NAN, 0.0, 0.0, 1.0] {
                    b.extend_from_slice(&v.to_le_bytes());
                }
                write_file(matches(dir), &b);
            },
        ),
        case(
            "matches shorter than its shape",
            Object("artifact_invalid", &["1.matches.npy"]),
            move |dir| {
                let mut b = npy_header("<f8", false, "(100, 5)");
                b.extend_from_slice(&[0u8; 80]);
                write_file(matches(dir), &b);
            },
        ),
        case(
            "matches of zero rows",
            Object("no_matches", &[]),
            move |dir| write_file(matches(dir), &npy_header("<f8", false, "(0, 5)")),
        ),
        case(
            "elevation not JSON",
            Object("artifact_invalid", &["1.elevation.json"]),
            move |dir| {
                std::fs::remove_file(matches(dir)).unwrap();
                write_file(elevation(dir), b"12 degrees");
            },
        ),
        case(
            "elevation 1e9 degrees",
            Object("artifact_invalid", &["1.elevation.json", "elevation_deg"]),
            move |dir| {
                std::fs::remove_file(matches(dir)).unwrap();
                write_file(elevation(dir), br#"{"elevation_deg": 1e9}"#);
            },
        ),
        case(
            "elevation of text",
            Object("artifact_invalid", &["1.elevation.json", "elevation_deg"]),
            move |dir| {
                std::fs::remove_file(matches(dir)).unwrap();
                write_file(elevation(dir), br#"{"elevation_deg": "high"}"#);
            },
        ),
        case(
            "elevation field missing",
            Object("artifact_invalid", &["1.elevation.json", "elevation_deg"]),
            move |dir| {
                std::fs::remove_file(matches(dir)).unwrap();
                write_file(elevation(dir), br#"{"elevation": 12}"#);
            },
        ),
        case(
            "elevation a FIFO",
            Object(
                "artifact_invalid",
                &["1.elevation.json", "not a regular file"],
            ),
            move |dir| {
                std::fs::remove_file(matches(dir)).unwrap();
                std::fs::remove_file(elevation(dir)).unwrap();
                let made = Command::new("mkfifo").arg(elevation(dir)).status();
                assert!(made.is_ok_and(|s| s.success()), "mkfifo");
            },
        ),
        case("no matches and no elevation", Labelled, move |dir| {
            std::fs::remove_file(matches(dir)).unwrap();
            std::fs::remove_file(elevation(dir)).unwrap();
        }),
    ]);
    cases
}

fn la3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_la3d"))
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// The report's entries for image 1 (`la3d label --report`).
fn unlabelled(report: &Value) -> Vec<&Value> {
    report["unlabelled"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|u| u["image_id"] == 1)
        .collect()
}

#[test]
fn every_malformed_input_ends_as_its_case_says() {
    let root = la3d_testkit::temp_dir("malformed");
    let base = root.join("base");
    la3d_testkit::synth_into(&base, 2, 3, la3d_synth::Profile::Clean);
    let cases = corpus();
    assert!(cases.len() >= 100, "{} cases", cases.len());
    let mut failures = Vec::new();
    for (i, c) in cases.iter().enumerate() {
        let dir = root.join(format!("case-{i}"));
        copy_dir(&base, &dir);
        (c.mutate)(&dir);
        let report_path = dir.join("report.json");
        let run = la3d()
            .args(["label", "--quiet", "--coco"])
            .arg(dir.join("instances.json"))
            .arg("--artifacts")
            .arg(dir.join("artifacts"))
            .arg("--out")
            .arg(dir.join("labels.json"))
            .arg("--report")
            .arg(&report_path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
        let crashed = run.status.code().is_none() || stderr.contains("panicked");
        let report: Option<Value> = std::fs::read(&report_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let outcome = match (&c.expect, &report) {
            _ if crashed => Err(format!("crashed: {stderr}")),
            (Expect::Refused(words), _) => {
                if run.status.success() {
                    Err("ran, but must be refused".into())
                } else if let Some(w) = words.iter().find(|w| !stderr.contains(**w)) {
                    Err(format!("the error lacks {w:?}: {stderr}"))
                } else if !stderr.contains("answered 400 bad_dataset: ") {
                    Err(format!("not the service's bad_dataset answer: {stderr}"))
                } else {
                    Ok(())
                }
            }
            (Expect::RefusedFirst(words), _) => {
                if run.status.success() {
                    Err("ran, but must be refused".into())
                } else {
                    match words.iter().find(|w| !stderr.contains(**w)) {
                        Some(w) => Err(format!("the error lacks {w:?}: {stderr}")),
                        None => Ok(()),
                    }
                }
            }
            (_, None) => Err(format!(
                "no report (exit {:?}): {stderr}",
                run.status.code()
            )),
            (Expect::Object(code, words), Some(r)) => {
                let entry = r["unlabelled"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|u| u["annotation_id"] == 1);
                match entry {
                    None => Err(format!("annotation 1 got a box; report {r}")),
                    Some(u) if u["code"] != *code => {
                        Err(format!("code {} not {code}: {u}", u["code"]))
                    }
                    Some(u) => match words
                        .iter()
                        .find(|w| !u["detail"].to_string().contains(**w))
                    {
                        Some(w) => Err(format!("the detail lacks {w:?}: {u}")),
                        None => Ok(()),
                    },
                }
            }
            (Expect::Scene(words), Some(r)) => {
                let mine = unlabelled(r);
                if mine.len() != 3 {
                    Err(format!(
                        "{} of image 1's 3 objects unlabelled: {r}",
                        mine.len()
                    ))
                } else if let Some(u) = mine.iter().find(|u| u["code"] != "scene_failed") {
                    Err(format!("not scene_failed: {u}"))
                } else {
                    let detail = mine[0]["detail"].to_string();
                    match words.iter().find(|w| !detail.contains(**w)) {
                        Some(w) => Err(format!("the scene's error lacks {w:?}: {detail}")),
                        None => Ok(()),
                    }
                }
            }
            (Expect::Labelled, Some(r)) => {
                if unlabelled(r).iter().any(|u| u["annotation_id"] == 1) {
                    Err(format!("annotation 1 got no box: {r}"))
                } else {
                    Ok(())
                }
            }
        };
        // Whatever happened to image 1, image 2's object has its answer (truncated, the
        // selection's reason) in every run that got as far as labelling.
        let other_lost = report.as_ref().is_some_and(|r| {
            !r["unlabelled"]
                .as_array()
                .unwrap()
                .iter()
                .any(|u| u["annotation_id"] == 4)
        });
        match outcome {
            Err(why) => failures.push(format!("{}: {why}", c.name)),
            Ok(()) if other_lost => failures.push(format!("{}: image 2's object lost", c.name)),
            Ok(()) => {}
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    eprintln!("{} malformed inputs tried", cases.len());
    assert!(
        failures.is_empty(),
        "{} of {} cases:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    std::fs::remove_dir_all(&root).ok();
}

/// The ensemble decodes every mask of an image at full size inside the coordinator, at
/// submission: an image whose masks would take more than the budget is refused, naming it,
/// before any is decoded (the masks here are empty RLE, tiny in the file).
#[test]
fn an_ensemble_submission_past_the_mask_budget_is_refused_naming_the_image() {
    let dir = la3d_testkit::temp_dir("ensemble-budget");
    let side = 16_384u64;
    let annotations: Vec<Value> = (1..=5)
        .map(|id| {
            json!({"id": id, "image_id": 7, "category_id": 62, "bbox": [0, 0, 10, 10],
                   "area": 100, "iscrowd": 0,
                   "segmentation": {"size": [side, side], "counts": [side * side]}})
        })
        .collect();
    let coco = json!({
        "images": [{"id": 7, "file_name": "big.jpg", "width": side, "height": side}],
        "categories": [{"id": 62, "name": "chair"}],
        "annotations": annotations,
    });
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::write(
        dir.join("instances.json"),
        serde_json::to_vec(&coco).unwrap(),
    )
    .unwrap();
    let run = la3d()
        .args(["label", "--quiet", "--method", "ensemble", "--coco"])
        .arg(dir.join("instances.json"))
        .arg("--out")
        .arg(dir.join("labels.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("image 7") && err.contains("5 masks") && err.contains("bad_dataset"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
