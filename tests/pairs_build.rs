//! `travpro pairs`: pairs, non-ground masks and lists built from generated annotations of each
//! kind (8-bit ids beside the images as RELLIS lays them out, 16-bit multi-value classes with a
//! GOOSE-style image suffix, palette and RGB colour maps, label folders), every output checked
//! against a recomputation here from the label values this test wrote (not the builder's code):
//! each pair's regions are of the right classes and cover at least min_region, counts and
//! distinct pairs per class pair, `{m}` matching, even/odd halves, masks pixel for pixel, the
//! summary's shares; determinism across runs, thread counts and relation order; bad inputs as
//! lines; spec errors and foreign files before any work; `eval --maps` and `grid-masks` → `bank`
//! on the outputs.

mod common;
use common::{text, travpro};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;
use travpro::seed::Rng;

const W: usize = 40;
const H: usize = 30;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum MapKind {
    Gray8,
    Gray16,
    Palette,
    Rgb,
}

/// A class of a generated dataset: its name and values (gray/16-bit/palette values, or RGB
/// packed as 0xRRGGBB).
struct Class {
    name: &'static str,
    values: Vec<u32>,
    nonground: bool,
}

fn rgb_of(v: u32) -> [u8; 3] {
    [(v >> 16) as u8, (v >> 8) as u8, v as u8]
}

/// The palette of the palette maps: index i has this colour (all distinct).
fn palette_color(i: u32) -> [u8; 3] {
    [(i * 7 % 256) as u8, (255 - i) as u8, (i * 13 % 251) as u8]
}

fn write_map(path: &Path, kind: MapKind, vals: &[u32]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let f = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), W as u32, H as u32);
    let data: Vec<u8> = match kind {
        MapKind::Gray8 => {
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            vals.iter().map(|&v| v as u8).collect()
        }
        MapKind::Gray16 => {
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            vals.iter()
                .flat_map(|&v| (v as u16).to_be_bytes())
                .collect()
        }
        MapKind::Palette => {
            enc.set_color(png::ColorType::Indexed);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_palette((0..256).flat_map(palette_color).collect::<Vec<u8>>());
            vals.iter().map(|&v| v as u8).collect()
        }
        MapKind::Rgb => {
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            vals.iter().flat_map(|&v| rgb_of(v)).collect()
        }
    };
    let mut w = enc.write_header().unwrap();
    w.write_image_data(&data).unwrap();
}

fn write_image(path: &Path, w: u32, h: u32, seed: u64) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut rng = Rng::new(seed);
    let img = image::RgbImage::from_fn(w, h, |_, _| {
        let v = ((rng.uniform() + 1.0) * 127.0) as u8;
        image::Rgb([v, v / 2, 255 - v])
    });
    img.save(path).unwrap();
}

/// Label values in 5×5 blocks, each block one of a few values the image picks (class values and
/// unlabelled ones).
fn blocks(rng: &mut Rng, palette: &[u32]) -> Vec<u32> {
    let pick = |rng: &mut Rng, n: usize| ((rng.uniform() + 1.0) / 2.0 * n as f32) as usize % n;
    let k = 2 + pick(rng, 4);
    let chosen: Vec<u32> = (0..k).map(|_| palette[pick(rng, palette.len())]).collect();
    let per_block: Vec<u32> = (0..(W / 5) * (H / 5))
        .map(|_| chosen[pick(rng, k)])
        .collect();
    (0..W * H)
        .map(|i| per_block[(i / W / 5) * (W / 5) + (i % W) / 5])
        .collect()
}

/// A generated semantic dataset: image i at `images[i]`, its label values `maps[i]`.
struct Semantic {
    root: PathBuf,
    images: Vec<String>,
    maps: Vec<Vec<u32>>,
    classes: Vec<Class>,
    kind: MapKind,
}

impl Semantic {
    fn class_of(&self, v: u32) -> Option<usize> {
        self.classes.iter().position(|c| c.values.contains(&v))
    }
    /// Pixels of class c in image i.
    fn count(&self, i: usize, c: usize) -> usize {
        self.maps[i]
            .iter()
            .filter(|&&v| self.class_of(v) == Some(c))
            .count()
    }
    fn eligible(&self, c: usize, min_region: f64) -> Vec<usize> {
        (0..self.maps.len())
            .filter(|&i| {
                let n = self.count(i, c);
                n > 0 && n as f64 >= min_region * (W * H) as f64
            })
            .collect()
    }
    fn by_name(&self, n: &str) -> usize {
        self.classes.iter().position(|c| c.name == n).unwrap()
    }
    /// `classes = {…}` or `colors = {…}` of the spec.
    fn class_table(&self) -> String {
        let one = |v: u32| match self.kind {
            MapKind::Rgb => format!("{:?}", rgb_of(v)),
            _ => v.to_string(),
        };
        let entries: Vec<String> = self
            .classes
            .iter()
            .map(|c| {
                let vals = if c.values.len() == 1 {
                    one(c.values[0])
                } else {
                    format!(
                        "[{}]",
                        c.values
                            .iter()
                            .map(|&v| one(v))
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                };
                format!("{} = {vals}", c.name)
            })
            .collect();
        let key = if self.kind == MapKind::Rgb {
            "colors"
        } else {
            "classes"
        };
        format!("{key} = {{ {} }}", entries.join(", "))
    }
}

fn terrain_classes(kind: MapKind) -> Vec<Class> {
    let v = |a: u32| match kind {
        MapKind::Gray16 => a * 997 + 1000,
        MapKind::Rgb => a * 0x030507 + 0x102030,
        _ => a,
    };
    let c = |name, vals: &[u32], nonground| Class {
        name,
        values: vals.iter().map(|&a| v(a)).collect(),
        nonground,
    };
    vec![
        c("grass", &[3], false),
        c("concrete", &[10], false),
        c("mud", &[20], false),
        c("puddle", &[31, 32], false),
        c("sky", &[7], true),
        c("bush", &[19, 25], true),
    ]
}

/// `n` images with label maps of `kind` under `root`; `layout` gives (image path, label path).
fn semantic(
    root: &Path,
    kind: MapKind,
    n: usize,
    seed: u64,
    layout: &dyn Fn(usize) -> (String, String),
) -> Semantic {
    let classes = terrain_classes(kind);
    let unl = match kind {
        MapKind::Gray16 => vec![0, 65535],
        MapKind::Rgb => vec![0, 0xFFFFFF],
        _ => vec![0, 99],
    };
    let palette: Vec<u32> = classes
        .iter()
        .flat_map(|c| c.values.clone())
        .chain(unl)
        .collect();
    let mut rng = Rng::new(seed);
    let mut images = Vec::new();
    let mut maps = Vec::new();
    for i in 0..n {
        let (img, lab) = layout(i);
        let vals = blocks(&mut rng, &palette);
        write_map(&root.join(&lab), kind, &vals);
        if img.ends_with(".jpg") {
            std::fs::create_dir_all(root.join(&img).parent().unwrap()).unwrap();
            image::RgbImage::from_pixel(W as u32, H as u32, image::Rgb([90, 120, 60]))
                .save(root.join(&img))
                .unwrap();
        } else {
            write_image(&root.join(&img), W as u32, H as u32, i as u64);
        }
        images.push(img);
        maps.push(vals);
    }
    Semantic {
        root: root.to_path_buf(),
        images,
        maps,
        classes,
        kind,
    }
}

fn rows(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn run(spec: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["pairs", spec.to_str().unwrap()];
    args.extend_from_slice(extra);
    travpro(&args)
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "travpro pairs failed: {}", text(o));
}

/// The region's class in `ds` (its values must be exactly the class's) and its image index.
fn region_class(ds: &Semantic, r: &Value, label_of: &dyn Fn(&str) -> String) -> (usize, usize) {
    let image = r["image"].as_str().unwrap();
    let i = ds
        .images
        .iter()
        .position(|x| x == image)
        .unwrap_or_else(|| panic!("{image} is not an image"));
    assert_eq!(
        r["mask"].as_str().unwrap(),
        label_of(image),
        "the region's mask is its image's label map"
    );
    let keys: BTreeSet<&str> = r.as_object().unwrap().keys().map(String::as_str).collect();
    let vals: Vec<u32> = if ds.kind == MapKind::Rgb {
        assert_eq!(keys, BTreeSet::from(["image", "mask", "color"]));
        let c = &r["color"];
        let list: Vec<Value> = if c[0].is_array() {
            c.as_array().unwrap().clone()
        } else {
            vec![c.clone()]
        };
        list.iter()
            .map(|x| {
                let a: Vec<u32> = x
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap() as u32)
                    .collect();
                (a[0] << 16) | (a[1] << 8) | a[2]
            })
            .collect()
    } else {
        assert_eq!(keys, BTreeSet::from(["image", "mask", "label"]));
        match &r["label"] {
            Value::Array(a) => a.iter().map(|v| v.as_u64().unwrap() as u32).collect(),
            v => vec![v.as_u64().unwrap() as u32],
        }
    };
    let c = ds
        .classes
        .iter()
        .position(|c| c.values == vals)
        .unwrap_or_else(|| panic!("{vals:?} are no class's values"));
    if ds.classes[c].values.len() == 1 {
        assert!(
            !r.get("label").is_some_and(Value::is_array) && !r["color"][0].is_array(),
            "one value, not a list"
        );
    }
    (c, i)
}

/// Checks every output of a semantic run against the generated values: the classes, coverage,
/// counts and distinct pairs of each class pair, and the masks pixel for pixel.
fn check_semantic(
    ds: &Semantic,
    name: &str,
    min_region: f64,
    expect: &[(&str, &str, &str, usize)],
    label_of: &dyn Fn(&str) -> String,
    unlabelled_ng: bool,
    same_image: bool,
) {
    let lines = rows(&ds.root.join(format!("{name}.jsonl")));
    assert_eq!(lines, rows(&ds.root.join(format!("{name}.sem.jsonl"))));
    assert!(rows(&ds.root.join(format!("{name}.cond.jsonl"))).is_empty());
    // (class, image) of each side, per (pos class, neg class)
    type Sides = ((usize, usize), (usize, usize));
    let mut per: BTreeMap<(usize, usize), Vec<Sides>> = BTreeMap::new();
    for l in &lines {
        let (pc, pi) = region_class(ds, &l["pos"], label_of);
        let (nc, ni) = region_class(ds, &l["neg"], label_of);
        for (c, i) in [(pc, pi), (nc, ni)] {
            let n = ds.count(i, c);
            assert!(
                n > 0 && n as f64 >= min_region * (W * H) as f64,
                "{} in image {i}: {n} px",
                ds.classes[c].name
            );
        }
        if same_image {
            assert_eq!(pi, ni, "cross_image = false: one image");
        }
        let key = (pc, nc);
        let rel = expect
            .iter()
            .find(|e| (ds.by_name(e.0), ds.by_name(e.1)) == key)
            .unwrap_or_else(|| panic!("a pair of no expected class pair: {l}"));
        assert_eq!(l["relation"].as_str().unwrap(), rel.2);
        per.entry(key).or_default().push(((pc, pi), (nc, ni)));
    }
    for (a, b, _, count) in expect {
        let (ca, cb) = (ds.by_name(a), ds.by_name(b));
        let (ea, eb) = (ds.eligible(ca, min_region), ds.eligible(cb, min_region));
        let cands = if same_image {
            ea.iter().filter(|i| eb.contains(i)).count()
        } else {
            ea.len() * eb.len()
        };
        let got = per.get(&(ca, cb)).cloned().unwrap_or_default();
        if cands == 0 {
            assert!(got.is_empty(), "{a}>{b} has no candidates");
            continue;
        }
        assert_eq!(got.len(), *count, "{a}>{b}: pairs");
        let distinct: BTreeSet<_> = got.iter().collect();
        assert_eq!(
            distinct.len(),
            (*count).min(cands),
            "{a}>{b}: distinct pairs while candidates remain"
        );
    }
    // masks: 255 where the class is non-ground (or the value unlabelled, by the rule), else 0
    let ng = rows(&ds.root.join(format!("{name}.nonground.jsonl")));
    assert_eq!(ng.len(), ds.images.len());
    for (i, row) in ng.iter().enumerate() {
        assert_eq!(row["image"].as_str().unwrap(), ds.images[i]);
        let want_path = format!(
            "{name}/nonground/{}.png",
            Path::new(&ds.images[i])
                .with_extension("")
                .to_str()
                .unwrap()
        );
        assert_eq!(row["mask"].as_str().unwrap(), want_path);
        let m = image::open(ds.root.join(&want_path)).unwrap();
        assert_eq!(m.color(), image::ColorType::L8);
        let m = m.into_luma8();
        assert_eq!((m.width() as usize, m.height() as usize), (W, H));
        for (p, &v) in m.as_raw().iter().zip(&ds.maps[i]) {
            let want = match ds.class_of(v) {
                Some(c) => ds.classes[c].nonground,
                None => unlabelled_ng,
            };
            assert_eq!(*p, if want { 255 } else { 0 }, "image {i} value {v}");
        }
    }
    // the summary's shares and regions
    let s: Value = serde_json::from_slice(
        &std::fs::read(ds.root.join(format!("{name}/summary.json"))).unwrap(),
    )
    .unwrap();
    let src = &s["sources"][0];
    let total = (ds.maps.len() * W * H) as f64;
    for (c, class) in ds.classes.iter().enumerate() {
        let px: usize = (0..ds.maps.len()).map(|i| ds.count(i, c)).sum();
        let e = &src["classes"][class.name];
        assert!((e["pixel_share"].as_f64().unwrap() - px as f64 / total).abs() < 1e-12);
        assert_eq!(
            e["regions"].as_u64().unwrap() as usize,
            ds.eligible(c, min_region).len()
        );
    }
    let unl = ds
        .maps
        .iter()
        .flatten()
        .filter(|&&v| ds.class_of(v).is_none())
        .count();
    assert!((src["unlabelled_share"].as_f64().unwrap() - unl as f64 / total).abs() < 1e-12);
    assert_eq!(
        src["label_maps_read"].as_u64().unwrap() as usize,
        ds.images.len()
    );
}

/// Every file below `dir`, path → bytes.
fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    walkdir::WalkDir::new(dir)
        .into_iter()
        .map(|e| e.unwrap())
        .filter(|e| e.file_type().is_file())
        .map(|e| {
            (
                e.path().strip_prefix(dir).unwrap().to_path_buf(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

const REL: &str = r#"relations = ["concrete, grass > mud, puddle", { rule = "grass > concrete", name = "grass over concrete", per_class_pair = 7 }]"#;

fn expect_terrain() -> Vec<(&'static str, &'static str, &'static str, usize)> {
    vec![
        ("concrete", "mud", "concrete>mud", 12),
        ("concrete", "puddle", "concrete>puddle", 12),
        ("grass", "mud", "grass>mud", 12),
        ("grass", "puddle", "grass>puddle", 12),
        ("grass", "concrete", "grass over concrete", 7),
    ]
}

/// RELLIS's layout: `<seq>/cam/<x>.jpg` with the label maps in the sibling folder
/// `<seq>/cam_label_id/<x>.png`, both below the walked folder (the label PNGs are never taken as
/// images); 8-bit ids. Also: the same outputs whatever the thread count, on a rerun, and with the
/// relations in another order.
#[test]
fn gray8_ids_beside_the_images() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Gray8, 14, 1, &|i| {
        let seq = format!("seq{:02}", i % 3);
        (
            format!("rellis/{seq}/cam/f{i:03}.jpg"),
            format!("rellis/{seq}/cam_label_id/f{i:03}.png"),
        )
    });
    let mut ds = ds;
    // the walk's order: sorted by path
    let mut order: Vec<usize> = (0..ds.images.len()).collect();
    order.sort_by(|&a, &b| ds.images[a].cmp(&ds.images[b]));
    ds.images = order.iter().map(|&i| ds.images[i].clone()).collect();
    ds.maps = order.iter().map(|&i| ds.maps[i].clone()).collect();
    let spec = root.join("pairs.toml");
    let body = |rel: &str| {
        format!(
            "per_class_pair = 12\nmin_region = 0.05\n[[semantic]]\nname = \"rellis\"\nimages = \"rellis\"\n\
             label = \"rellis/{{dir}}_label_id/{{stem}}.png\"\n{}\nnonground = [\"sky\", \"bush\"]\n{rel}\n",
            ds.class_table()
        )
    };
    std::fs::write(&spec, body(REL)).unwrap();
    let label_of = |img: &str| {
        img.replace("/cam/", "/cam_label_id/")
            .replace(".jpg", ".png")
    };
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(["pairs", spec.to_str().unwrap()])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    ok(&o);
    check_semantic(
        &ds,
        "pairs",
        0.05,
        &expect_terrain(),
        &label_of,
        true,
        false,
    );
    let first = tree(&root.join("pairs"));
    let lines = std::fs::read(root.join("pairs.jsonl")).unwrap();
    // a rerun with 3 threads writes the same bytes (its own files are overwritten)
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(["pairs", "-q", spec.to_str().unwrap()])
        .env("RAYON_NUM_THREADS", "3")
        .output()
        .unwrap();
    ok(&o);
    assert_eq!(tree(&root.join("pairs")), first);
    assert_eq!(std::fs::read(root.join("pairs.jsonl")).unwrap(), lines);
    // the relations in another order: the same pairs
    let spec2 = root.join("other.toml");
    std::fs::write(
        &spec2,
        body(r#"relations = [{ per_class_pair = 7, rule = "grass > concrete", name = "grass over concrete" }, "grass, concrete > puddle, mud"]"#),
    )
    .unwrap();
    ok(&run(&spec2, &["--name", "again", "-q"]));
    assert_eq!(std::fs::read(root.join("again.jsonl")).unwrap(), lines);
    // --json prints the summary
    let o = run(&spec2, &["--name", "again", "--json"]);
    ok(&o);
    let j: Value = serde_json::from_slice(&o.stdout).unwrap();
    let file: Value =
        serde_json::from_slice(&std::fs::read(root.join("again/summary.json")).unwrap()).unwrap();
    assert_eq!(j, file);
    assert_eq!(j["totals"]["pairs"], 4 * 12 + 7);
    assert_ne!(
        j["spec_hash"],
        serde_json::from_slice::<Value>(&first[Path::new("summary.json")]).unwrap()["spec_hash"]
    );
}

/// GOOSE's layout (`images/<seq>/<x>_vis.png` → `labels/<seq>/<x>_ids.png`, other cameras' files
/// left out by the suffix), 16-bit values beyond 255, classes of several values (regions carry
/// `"label": [..]`); `unlabelled = "ground"`.
#[test]
fn gray16_multi_value_classes() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Gray16, 12, 2, &|i| {
        (
            format!("images/s{}/f{i:03}_vis.png", i % 2),
            format!("labels/s{}/f{i:03}_ids.png", i % 2),
        )
    });
    let mut ds = ds;
    let mut order: Vec<usize> = (0..ds.images.len()).collect();
    order.sort_by(|&a, &b| ds.images[a].cmp(&ds.images[b]));
    ds.images = order.iter().map(|&i| ds.images[i].clone()).collect();
    ds.maps = order.iter().map(|&i| ds.maps[i].clone()).collect();
    write_image(&root.join("images/s0/f000_nir.png"), 7, 7, 9); // another camera: not an image of this source
    let spec = root.join("goose.toml");
    std::fs::write(
        &spec,
        format!(
            "per_class_pair = 12\nmin_region = 0.05\nunlabelled = \"ground\"\n[[semantic]]\nname = \"goose\"\n\
             images = \"images\"\nlabel = \"labels/{{dir}}/{{stem}}_ids.png\"\nimage_suffix = \"_vis\"\n{}\n\
             nonground = [\"sky\", \"bush\"]\n{REL}\n",
            ds.class_table()
        ),
    )
    .unwrap();
    // run from the root with the spec's bare name: its folder is the current one
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(["pairs", "goose.toml"])
        .current_dir(&root)
        .output()
        .unwrap();
    ok(&o);
    let label_of = |img: &str| {
        img.replace("images/", "labels/")
            .replace("_vis.png", "_ids.png")
    };
    check_semantic(
        &ds,
        "pairs",
        0.05,
        &expect_terrain(),
        &label_of,
        false,
        false,
    );
    let lines = rows(&root.join("pairs.jsonl"));
    assert!(
        lines.iter().any(|l| l["neg"]["label"].is_array()),
        "puddle regions are multi-value"
    );
}

/// Palette PNGs: classes as palette indices, and the same maps read through their palette as
/// colours; the two give regions at the same places. `cross_image = false`.
#[test]
fn palette_maps_by_index_and_by_colour() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Palette, 10, 3, &|i| {
        (format!("img/{i:02}.png"), format!("lab/{i:02}.png"))
    });
    let by_index = format!(
        "per_class_pair = 12\nmin_region = 0.05\n[[semantic]]\nname = \"p\"\nimages = \"img\"\nlabel = \"lab/{{stem}}.png\"\n\
         cross_image = false\n{}\nnonground = [\"sky\", \"bush\"]\n{REL}\n",
        ds.class_table()
    );
    std::fs::write(root.join("a.toml"), &by_index).unwrap();
    ok(&run(&root.join("a.toml"), &["-q"]));
    let label_of = |img: &str| img.replace("img/", "lab/");
    check_semantic(&ds, "pairs", 0.05, &expect_terrain(), &label_of, true, true);
    // colours through the palette
    let colors: Vec<String> = ds
        .classes
        .iter()
        .map(|c| {
            let cs: Vec<String> = c
                .values
                .iter()
                .map(|&v| format!("{:?}", palette_color(v)))
                .collect();
            if cs.len() == 1 {
                format!("{} = {}", c.name, cs[0])
            } else {
                format!("{} = [{}]", c.name, cs.join(", "))
            }
        })
        .collect();
    let by_colour = by_index.replace(
        &ds.class_table(),
        &format!("colors = {{ {} }}", colors.join(", ")),
    );
    std::fs::write(root.join("b.toml"), by_colour).unwrap();
    ok(&run(&root.join("b.toml"), &["-q", "--name", "colour"]));
    let a = rows(&root.join("pairs.jsonl"));
    let b = rows(&root.join("colour.jsonl"));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        for side in ["pos", "neg"] {
            assert_eq!(x[side]["image"], y[side]["image"]);
            assert!(y[side]["color"].is_array() && y[side].get("label").is_none());
        }
    }
    let ma = tree(&root.join("pairs/nonground"));
    assert_eq!(ma, tree(&root.join("colour/nonground")), "the same masks");
}

/// RGB label maps (RUGD's format) with `colors`: regions carry `"color": [r, g, b]`.
#[test]
fn rgb_colour_maps() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Rgb, 12, 4, &|i| {
        (
            format!("frames/v/v_{i:03}.png"),
            format!("annotations/v/v_{i:03}.png"),
        )
    });
    std::fs::write(
        root.join("rugd.toml"),
        format!(
            "per_class_pair = 12\nmin_region = 0.05\n[[semantic]]\nname = \"rugd\"\nimages = \"frames\"\n\
             label = \"annotations/{{dir}}/{{stem}}.png\"\n{}\nnonground = [\"sky\", \"bush\"]\n{REL}\n",
            ds.class_table()
        ),
    )
    .unwrap();
    ok(&run(&root.join("rugd.toml"), &["-q"]));
    check_semantic(
        &ds,
        "pairs",
        0.05,
        &expect_terrain(),
        &|i: &str| i.replace("frames/", "annotations/"),
        true,
        false,
    );
}

/// Label folders (RSCD's layout): `{m}` and `{u}` match the same text on both sides, `*` any
/// field, even/odd halves of the sorted path list, every image's label its folder's name.
#[test]
fn label_folders_patterns_and_halves() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let mut labels = Vec::new();
    for f in ["dry", "wet", "water"] {
        for m in ["asphalt", "concrete"] {
            for u in ["smooth", "severe"] {
                labels.push(format!("{f}_{m}_{u}"));
            }
        }
        labels.push(format!("{f}_gravel"));
    }
    labels.push("ice".into());
    labels.push("fresh_snow".into());
    let mut all = Vec::new();
    for (k, l) in labels.iter().enumerate() {
        for j in 0..(3 + k % 3) {
            let p = format!("rscd/train/{l}/{j:05}.jpg");
            std::fs::create_dir_all(root.join(&p).parent().unwrap()).unwrap();
            image::RgbImage::from_pixel(9, 6, image::Rgb([k as u8, j as u8, 0]))
                .save(root.join(&p))
                .unwrap();
            all.push(p);
        }
    }
    all.sort();
    let spec = |select: &str| {
        format!(
            "per_class_pair = 6\n[[image_labels]]\nname = \"rscd\"\nimages = \"rscd/train\"\nselect = \"{select}\"\n\
             relations = [\"dry_{{m}}_{{u}}, wet_{{m}}_{{u}} > water_{{m}}_{{u}}\", \"dry_asphalt_*, wet_asphalt_* > ice, fresh_snow\", \
             {{ rule = \"{{c}}_{{m}}_smooth > {{c}}_{{m}}_severe\", per_class_pair = 4 }}, \"dry_{{m}} > wet_{{m}}\"]\n"
        )
    };
    let mut seen = BTreeMap::new();
    for (select, keep) in [("even", 0usize), ("odd", 1)] {
        std::fs::write(root.join(format!("{select}.toml")), spec(select)).unwrap();
        ok(&run(
            &root.join(format!("{select}.toml")),
            &["-q", "--name", select],
        ));
        let half: BTreeSet<&str> = all
            .iter()
            .enumerate()
            .filter(|(i, _)| i % 2 == keep)
            .map(|(_, p)| p.as_str())
            .collect();
        let lines = rows(&root.join(format!("{select}.cond.jsonl")));
        assert_eq!(lines, rows(&root.join(format!("{select}.jsonl"))));
        let mut per: BTreeMap<(String, String), usize> = BTreeMap::new();
        for l in &lines {
            let mut side = |s: &str| -> String {
                let r = &l[s];
                assert_eq!(r.as_object().unwrap().len(), 1, "a whole image: {r}");
                let p = r["image"].as_str().unwrap();
                assert!(half.contains(p), "{p} is not in the {select} half");
                seen.insert(p.to_string(), select);
                p.split('/').nth(2).unwrap().to_string()
            };
            let (a, b) = (side("pos"), side("neg"));
            *per.entry((a, b)).or_default() += 1;
        }
        // the class pairs, expanded here by hand
        let mut want: BTreeMap<(String, String), usize> = BTreeMap::new();
        for m in ["asphalt", "concrete"] {
            for u in ["smooth", "severe"] {
                for f in ["dry", "wet"] {
                    want.insert((format!("{f}_{m}_{u}"), format!("water_{m}_{u}")), 6);
                }
            }
            for c in ["dry", "wet", "water"] {
                want.insert((format!("{c}_{m}_smooth"), format!("{c}_{m}_severe")), 4);
            }
        }
        for f in ["dry", "wet"] {
            for u in ["smooth", "severe"] {
                for s in ["ice", "fresh_snow"] {
                    want.insert((format!("{f}_asphalt_{u}"), s.to_string()), 6);
                }
            }
        }
        want.insert(("dry_gravel".into(), "wet_gravel".into()), 6);
        assert_eq!(per, want, "{select}: class pairs and counts");
        let s: Value = serde_json::from_slice(
            &std::fs::read(root.join(format!("{select}/summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(
            s["sources"][0]["images"].as_u64().unwrap() as usize,
            half.len()
        );
        assert_eq!(
            s["totals"]["cond_pairs"].as_u64().unwrap() as usize,
            want.values().sum::<usize>()
        );
    }
    assert!(seen.values().any(|s| *s == "even") && seen.values().any(|s| *s == "odd"));
}

/// An image without a label map, a label map of another size, an unreadable label map and an
/// unreadable image: one line each naming the file, the rest processed, exit 1.
#[test]
fn bad_inputs_are_reported_and_the_rest_processed() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Gray8, 8, 5, &|i| {
        (format!("img/{i}.png"), format!("lab/{i}.png"))
    });
    std::fs::remove_file(root.join("lab/1.png")).unwrap();
    image::GrayImage::new(5, 5)
        .save(root.join("lab/2.png"))
        .unwrap();
    std::fs::write(root.join("lab/3.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    std::fs::write(root.join("img/4.png"), b"garbage").unwrap();
    std::fs::write(
        root.join("s.toml"),
        format!("[[semantic]]\nname = \"x\"\nimages = \"img\"\nlabel = \"lab/{{stem}}.png\"\n{}\n{REL}\n", ds.class_table()),
    )
    .unwrap();
    let o = run(&root.join("s.toml"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    let skipped: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("travpro: skipped"))
        .collect();
    assert_eq!(skipped.len(), 4, "{err}");
    for (img, what) in [
        ("img/1.png", "no label map lab/1.png"),
        (
            "img/2.png",
            "label map lab/2.png is 5x5, the image is 40x30",
        ),
        ("img/3.png", "lab/3.png: not a readable PNG"),
        ("img/4.png", "not a readable image"),
    ] {
        let want = format!("travpro: skipped {img}: ");
        assert!(
            skipped
                .iter()
                .any(|l| l.starts_with(&want) && l.contains(what)),
            "{img}: {err}"
        );
    }
    assert!(
        err.contains("4 failed (paths relative to the root"),
        "{err}"
    );
    let ng = rows(&root.join("pairs.nonground.jsonl"));
    let imgs: Vec<&str> = ng.iter().map(|r| r["image"].as_str().unwrap()).collect();
    assert_eq!(imgs, ["img/0.png", "img/5.png", "img/6.png", "img/7.png"]);
    let s: Value =
        serde_json::from_slice(&std::fs::read(root.join("pairs/summary.json")).unwrap()).unwrap();
    assert_eq!(s["totals"]["failed"], 4);
    assert_eq!(s["sources"][0]["label_maps_read"], 4);
    for l in rows(&root.join("pairs.jsonl")) {
        for side in ["pos", "neg"] {
            assert!(imgs.contains(&l[side]["image"].as_str().unwrap()));
        }
    }
}

/// Spec errors: each exits 2 before any work (nothing written), naming the key or relation.
#[test]
fn spec_errors_exit_2_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Gray8, 3, 6, &|i| {
        (format!("img/{i}.png"), format!("lab/{i}.png"))
    });
    for l in ["dry_x", "wet_x", "water_y"] {
        write_image(&root.join(format!("c/{l}/0.png")), 4, 4, 1);
    }
    let table = ds.class_table();
    let sem = |extra: &str| {
        format!("[[semantic]]\nname = \"s\"\nimages = \"img\"\nlabel = \"lab/{{stem}}.png\"\n{table}\n{extra}\n")
    };
    let il = |rel: &str| {
        format!("[[image_labels]]\nname = \"c\"\nimages = \"c\"\nrelations = [{rel}]\n")
    };
    let cases: Vec<(String, Vec<&str>)> = vec![
        (format!("sed = 1\n{}", sem("")), vec!["unknown field `sed`"]),
        (sem("colour = 3"), vec!["unknown field `colour`"]),
        (
            sem(r#"relations = [{ rule = "grass > mud", nmae = "x" }]"#),
            vec!["unknown field `nmae`"],
        ),
        (
            sem(r#"relations = ["grass > gravel"]"#),
            vec!["\"grass > gravel\"", "\"gravel\" is not a class"],
        ),
        (
            sem(r#"relations = ["grass > grass"]"#),
            vec!["grass>grass", "one class on both sides"],
        ),
        (
            sem(r#"relations = ["grass > mud", "grass, concrete > mud"]"#),
            vec!["both give the class pair grass>mud"],
        ),
        (
            sem(r#"relations = ["grass > mud", "mud > grass"]"#),
            vec!["reverses grass>mud"],
        ),
        (
            sem("nonground = [\"sky\"]\nrelations = [\"grass > sky\"]"),
            vec!["non-ground class"],
        ),
        (
            sem("nonground = [\"skye\"]"),
            vec!["\"skye\" is not one of its classes"],
        ),
        (
            sem(r#"relations = ["grass >> mud"]"#),
            vec!["exactly one '>'"],
        ),
        (sem("select = \"third\""), vec!["third"]),
        (
            sem("").replace("lab/{stem}", "lab/{stme}"),
            vec!["unknown placeholder {stme}"],
        ),
        (
            sem("").replace("images = \"img\"", "images = \"../img\""),
            vec!["leaves the root"],
        ),
        (
            sem("").replace("images = \"img\"", "images = \"nowhere\""),
            vec!["no such folder"],
        ),
        (
            format!("{}colors = {{ a = [1, 2, 3] }}\n", sem("")),
            vec!["either `classes`", "not both"],
        ),
        (
            sem("").replace("mud = 20", "mud = 3"),
            vec!["value 3 is in two classes"],
        ),
        (
            il(r#""dry_{m} > water_{m}""#),
            vec!["\"dry_{m} > water_{m}\"", "no two labels match"],
        ),
        (il(r#""dry_x > ice""#), vec!["\"ice\" matches no label"]),
        (
            il(r#""dry_* > dry_x""#),
            vec!["dry_x>dry_x", "one class on both sides"],
        ),
        (
            format!("min_region = 2\n{}", sem("")),
            vec!["min_region = 2"],
        ),
        (
            format!("{}{}", sem(""), sem("")),
            vec!["two sources are named \"s\""],
        ),
        (
            String::new(),
            vec!["no [[semantic]] or [[image_labels]] source"],
        ),
        (
            format!("per_class_pair = 1000001\n{}", sem("")),
            vec!["per_class_pair = 1000001 is outside travpro's bound 1..=1000000"],
        ),
        (
            format!("per_class_pair = 0\n{}", sem("")),
            vec!["per_class_pair = 0 is outside"],
        ),
        (
            sem(r#"relations = [{ rule = "grass > mud", per_class_pair = 18446744073709551615 }]"#),
            vec![
                "\"grass > mud\"",
                "per_class_pair = 18446744073709551615 is outside",
            ],
        ),
        (
            {
                let six = sem(
                    r#"relations = ["concrete, grass > mud, puddle", "concrete > grass", "mud > puddle"]"#,
                );
                format!(
                    "per_class_pair = 1000000\n{six}{}",
                    six.replace("name = \"s\"", "name = \"t\"")
                )
            },
            vec!["ask for 12000000 pairs, over travpro's bound 10000000"],
        ),
    ];
    for (k, (body, want)) in cases.iter().enumerate() {
        let spec = root.join(format!("bad{k}.toml"));
        std::fs::write(&spec, body).unwrap();
        let o = run(&spec, &[]);
        let e = text(&o);
        assert_eq!(o.status.code(), Some(2), "case {k}: {e}");
        for w in want {
            assert!(e.contains(w), "case {k}: {w:?} not in {e}");
        }
        assert!(
            !root.join("pairs").exists() && !root.join("pairs.jsonl").exists(),
            "case {k} wrote files"
        );
    }
    // two images whose masks would share a path
    write_image(&root.join("img/0.jpg"), W as u32, H as u32, 2);
    std::fs::write(root.join("dup.toml"), sem("")).unwrap();
    let o = run(&root.join("dup.toml"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("would share the mask pairs/nonground/img/0.png"),
        "{}",
        text(&o)
    );
    assert!(!root.join("pairs").exists());
    let o = run(&root.join("dup.toml"), &["--name", "../x"]);
    assert_eq!(o.status.code(), Some(2));
}

/// A file travpro did not write (or one it wrote and someone changed) is never overwritten.
#[test]
fn never_overwrites_a_file_it_did_not_write() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let ds = semantic(&root, MapKind::Gray8, 4, 7, &|i| {
        (format!("img/{i}.png"), format!("lab/{i}.png"))
    });
    let spec = root.join("s.toml");
    std::fs::write(&spec, format!("[[semantic]]\nname = \"x\"\nimages = \"img\"\nlabel = \"lab/{{stem}}.png\"\n{}\n{REL}\n", ds.class_table())).unwrap();
    std::fs::write(root.join("pairs.cond.jsonl"), "mine\n").unwrap();
    let o = run(&spec, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("pairs.cond.jsonl exists and travpro pairs did not write it"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read(root.join("pairs.cond.jsonl")).unwrap(),
        b"mine\n"
    );
    std::fs::remove_file(root.join("pairs.cond.jsonl")).unwrap();
    ok(&run(&spec, &["-q"]));
    ok(&run(&spec, &["-q"])); // its own files: rewritten
    std::fs::write(root.join("pairs.jsonl"), "edited\n").unwrap();
    let o = run(&spec, &["-q"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert_eq!(
        std::fs::read(root.join("pairs.jsonl")).unwrap(),
        b"edited\n"
    );
    std::fs::remove_file(root.join("pairs.jsonl")).unwrap();
    image::GrayImage::new(3, 3)
        .save(root.join("pairs/nonground/img/2.png"))
        .unwrap();
    let o = run(&spec, &["-q"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("is not a non-ground mask travpro pairs wrote"),
        "{}",
        text(&o)
    );
    std::fs::write(root.join("pairs/summary.json"), "{}").unwrap();
    let o = run(&spec, &["-q", "--name", "pairs"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("summary.json exists and travpro pairs did not write it"),
        "{}",
        text(&o)
    );
}

/// A class pair with no eligible region on a side is skipped with a warning; a class pair with
/// fewer candidates than asked repeats them, every candidate drawn ⌊n/N⌋ or ⌈n/N⌉ times.
#[test]
fn skips_and_repeats_are_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    for l in ["a", "b"] {
        for j in 0..3 {
            write_image(&root.join(format!("c/{l}/{j}.png")), 4, 4, j);
        }
    }
    let c = classes_without_mud(&root);
    std::fs::write(
        root.join("s.toml"),
        format!(
            "per_class_pair = 40\n[[image_labels]]\nname = \"c\"\nimages = \"c\"\nrelations = [\"a > b\"]\n\
             [[semantic]]\nname = \"s\"\nimages = \"img\"\nlabel = \"lab/{{stem}}.png\"\n{c}\nrelations = [\"grass > mud\"]\n"
        ),
    )
    .unwrap();
    let o = run(&root.join("s.toml"), &[]);
    ok(&o);
    assert!(
        text(&o).contains("warning: s: grass>mud: no eligible region of mud: skipped"),
        "{}",
        text(&o)
    );
    let lines = rows(&root.join("pairs.cond.jsonl"));
    assert_eq!(lines.len(), 40);
    let mut n: HashMap<(String, String), usize> = HashMap::new();
    for l in &lines {
        *n.entry((
            l["pos"]["image"].as_str().unwrap().into(),
            l["neg"]["image"].as_str().unwrap().into(),
        ))
        .or_default() += 1;
    }
    assert_eq!(n.len(), 9);
    assert!(n.values().all(|&k| k == 4 || k == 5), "{n:?}");
    let s: Value =
        serde_json::from_slice(&std::fs::read(root.join("pairs/summary.json")).unwrap()).unwrap();
    let cond = s["sources"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["name"] == "c")
        .unwrap();
    assert_eq!(cond["class_pairs"][0]["repeats"], 31);
    assert_eq!(s["totals"]["skipped_class_pairs"], 1);
}

/// Label maps whose mud never reaches min_region; returns the class table.
fn classes_without_mud(root: &Path) -> String {
    let mut vals = vec![3u32; W * H];
    vals[0] = 20; // one mud pixel: below min_region
    for i in 0..2 {
        write_map(&root.join(format!("lab/{i}.png")), MapKind::Gray8, &vals);
        write_image(&root.join(format!("img/{i}.png")), W as u32, H as u32, i);
    }
    "classes = { grass = 3, mud = 20 }".into()
}

/// The outputs are what `eval --maps` (pairs and `--nonground`) and `grid-masks` → `bank
/// --ground-masks` read: no line errors, and the bank finds a mask for every token file.
#[test]
fn eval_and_bank_read_the_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("R");
    let sem = semantic(&root, MapKind::Rgb, 6, 8, &|i| {
        (format!("sc/{i}.png"), format!("lab/{i}.png"))
    });
    for l in ["dry", "wet"] {
        for j in 0..2 {
            write_image(&root.join(format!("cl/{l}/{j}.png")), 16, 16, j);
        }
    }
    std::fs::write(
        root.join("s.toml"),
        format!(
            "per_class_pair = 5\nmin_region = 0.05\n[[semantic]]\nname = \"s\"\nimages = \"sc\"\nlabel = \"lab/{{stem}}.png\"\n{}\n\
             nonground = [\"sky\", \"bush\"]\n{REL}\n[[image_labels]]\nname = \"c\"\nimages = \"cl\"\nrelations = [\"dry > wet\"]\n",
            sem.class_table()
        ),
    )
    .unwrap();
    ok(&run(&root.join("s.toml"), &["-q"]));
    // maps for every image at a 6x8 grid: d and π
    let maps = tmp.path().join("maps");
    let imgs: Vec<String> = sem
        .images
        .iter()
        .cloned()
        .chain(
            ["dry", "wet"]
                .iter()
                .flat_map(|l| (0..2).map(move |j| format!("cl/{l}/{j}.png"))),
        )
        .collect();
    for (k, p) in imgs.iter().enumerate() {
        let stem = maps.join(Path::new(p).with_extension(""));
        std::fs::create_dir_all(stem.parent().unwrap()).unwrap();
        let d: Vec<f32> = (0..48).map(|i| ((i * 7 + k * 3) % 11) as f32).collect();
        let write = |suffix: &str, v: &[f32]| {
            let mut s = stem.as_os_str().to_owned();
            s.push(suffix);
            travpro::pipeline::output::write_npy(&PathBuf::from(s), &[6, 8], v).unwrap();
        };
        write(".preference.npy", &d);
        write(
            ".nonground.npy",
            &d.iter().map(|x| x / 11.0).collect::<Vec<_>>(),
        );
    }
    let o = travpro(&[
        "eval",
        "--maps",
        maps.to_str().unwrap(),
        "--pairs",
        root.join("pairs.jsonl").to_str().unwrap(),
        "--nonground",
        root.join("pairs.nonground.jsonl").to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let e: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(e["skipped"], 0, "{}", text(&o));
    assert_eq!(
        e["pairs"].as_u64().unwrap() as usize,
        rows(&root.join("pairs.jsonl")).len()
    );
    assert!(e["nonground_auroc"].is_number());
    assert!(
        e["relations"]["grass over concrete"].is_object() && e["relations"]["dry>wet"].is_object()
    );
    // grid-masks on the mask tree → ground masks at the images' paths; tokens [6, 8, 4] per image
    let ground = tmp.path().join("ground");
    let o = travpro(&[
        "grid-masks",
        "--grid",
        "6x8",
        "-o",
        ground.to_str().unwrap(),
        root.join("pairs/nonground").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let tokens = tmp.path().join("tokens");
    let mut expect_ground = 0usize;
    for (k, p) in sem.images.iter().enumerate() {
        let t = tokens.join(Path::new(p).with_extension("npy"));
        std::fs::create_dir_all(t.parent().unwrap()).unwrap();
        let v: Vec<f32> = (0..6 * 8 * 4)
            .map(|i| ((i * 31 + k * 17) % 13) as f32 / 13.0)
            .collect();
        travpro::pipeline::output::write_npy(&t, &[6, 8, 4], &v).unwrap();
        // 40x30 on 6x8: 5x5 windows, each one block of one value
        for cy in 0..6 {
            for cx in 0..8 {
                let v = sem.maps[k][(cy * 5) * W + cx * 5];
                let ng = sem.class_of(v).is_none_or(|c| sem.classes[c].nonground);
                expect_ground += usize::from(!ng);
            }
        }
    }
    let stats = tmp.path().join("stats.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "-o",
        stats.to_str().unwrap(),
        tokens.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = travpro(&[
        "bank",
        "--stats",
        stats.to_str().unwrap(),
        "--k",
        "2",
        "--iters",
        "2",
        "--ground-masks",
        ground.to_str().unwrap(),
        "--json",
        "-o",
        tmp.path().join("bank.safetensors").to_str().unwrap(),
        tokens.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let b: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(b["tokens"].as_u64().unwrap() as usize, expect_ground, "{b}");
}

/// SplitMix64 against its published first outputs (seed 1234567).
#[test]
fn splitmix64_reference_values() {
    let mut r = travpro::seed::SplitMix64::new(1234567);
    assert_eq!(
        [r.next_u64(), r.next_u64(), r.next_u64()],
        [
            6457827717110365317,
            3203168211198807973,
            9817491932198370423
        ]
    );
    let mut r = travpro::seed::SplitMix64::new(9);
    let mut hist = [0usize; 3];
    for _ in 0..30000 {
        hist[r.below(3) as usize] += 1;
    }
    assert!(hist.iter().all(|&h| (9500..10500).contains(&h)), "{hist:?}");
}

/// The region kinds `travpro pairs` writes reach every Rust reader: `parse_region` takes
/// `"label": [..]` and `"color"`, refuses any other key (an old reader would have taken a
/// `color` region as "all non-zero pixels"), and `select` picks the values this test wrote
/// (through a palette for colours too); `fit-teacher`'s region weights pool them.
#[test]
fn region_kinds_reach_the_readers() {
    use travpro::pipeline::pairs::{
        parse_pairs, read_mask, region_mask, RegionKind, Resolver, Select,
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let mut rng = Rng::new(11);
    let g16 = blocks(&mut rng, &[1000, 40000, 65535, 7]);
    let rgb = blocks(&mut rng, &[0x102030, 0x00FF00, 0xFFFFFF]);
    let pal = blocks(&mut rng, &[1, 2, 200, 2, 2]);
    for (v, name) in [(&g16, "g16"), (&rgb, "rgb"), (&pal, "pal")] {
        assert!(
            v.iter().collect::<BTreeSet<_>>().len() > 1,
            "{name}: more than one value"
        );
    }
    write_map(&root.join("g16.png"), MapKind::Gray16, &g16);
    write_map(&root.join("rgb.png"), MapKind::Rgb, &rgb);
    write_map(&root.join("pal.png"), MapKind::Palette, &pal);
    write_image(&root.join("a.png"), W as u32, H as u32, 1);
    let file = root.join("p.jsonl");
    let (c1, c200) = (palette_color(1), palette_color(200));
    let line2 = format!(
        r#"{{"pos": {{"image": "a.png", "mask": "pal.png", "color": [{c1:?}, {c200:?}]}}, "neg": {{"image": "a.png", "mask": "g16.png", "label": 7}}}}"#
    );
    let text = [
        r#"{"pos": {"image": "a.png", "mask": "g16.png", "label": [1000, 65535]}, "neg": {"image": "a.png", "mask": "rgb.png", "color": [16, 32, 48]}}"#,
        line2.as_str(),
        r#"{"pos": {"image": "a.png", "mask": "rgb.png", "colour": [16, 32, 48]}, "neg": {"image": "a.png"}}"#,
        r#"{"pos": {"image": "a.png", "mask": "rgb.png", "color": [16, 32]}, "neg": {"image": "a.png"}}"#,
        r#"{"pos": {"image": "a.png", "mask": "g16.png", "label": []}, "neg": {"image": "a.png"}}"#,
        r#"{"pos": {"image": "a.png", "mask": "g16.png", "label": 3, "color": [1, 2, 3]}, "neg": {"image": "a.png"}}"#,
        r#"{"pos": {"image": "a.png", "point": [1, 2], "label": 3}, "neg": {"image": "a.png"}}"#,
    ]
    .join("\n");
    let (pairs, errors) = parse_pairs(&text, &file, &Resolver::new(&file, None).unwrap());
    assert_eq!(pairs.len(), 2);
    let msgs: Vec<String> = errors.iter().map(|e| format!("{e}")).collect();
    assert_eq!(msgs.len(), 5, "{msgs:?}");
    for (m, want) in msgs.iter().zip([
        "unknown region key \"colour\"",
        "\"color\" must be [r, g, b]",
        "\"label\" is an empty list",
        "either \"label\" or \"color\"",
        "\"label\" needs a \"mask\", not a \"point\"",
    ]) {
        assert!(m.contains(want), "{m}");
    }
    let want = |vals: &[u32], pick: &dyn Fn(u32) -> bool| -> Vec<bool> {
        vals.iter().map(|&v| pick(v)).collect()
    };
    let sel = |r: &travpro::pipeline::pairs::Region| region_mask(r, W, H).unwrap();
    assert_eq!(sel(&pairs[0].pos), want(&g16, &|v| v == 1000 || v == 65535));
    assert_eq!(sel(&pairs[0].neg), want(&rgb, &|v| v == 0x102030));
    assert_eq!(
        sel(&pairs[1].pos),
        want(&pal, &|v| v == 1 || v == 200),
        "palette colours 1 and 200"
    );
    assert_eq!(sel(&pairs[1].neg), want(&g16, &|v| v == 7));
    assert!(
        matches!(&pairs[0].neg.kind, RegionKind::Mask { select: Select::Colors(c), .. } if c == &[[16, 32, 48]])
    );
    // a colour region on a gray map and a label region on a colour map are errors, not guesses
    let g = read_mask(&root.join("g16.png")).unwrap();
    assert!(g
        .select(&Select::Colors(vec![[0, 0, 0]]), Path::new("g16.png"))
        .is_err());
    let c = read_mask(&root.join("rgb.png")).unwrap();
    assert!(c
        .select(&Select::Labels(vec![0]), Path::new("rgb.png"))
        .is_err());
    // fit-teacher pools a colour region like any mask: coverage of 5x5 blocks on a 6x8 grid
    let w = travpro::pipeline::fit_teacher::region_weights(&pairs[0].neg, 6, 8).unwrap();
    for cy in 0..6 {
        for cx in 0..8 {
            let v = rgb[(cy * 5) * W + cx * 5];
            assert_eq!(w[cy * 8 + cx], if v == 0x102030 { 1.0 } else { 0.0 });
        }
    }
}

/// Every committed spec in examples/pairs/ parses, and its classes and relations check out: run
/// on an empty copy of its layout (RSCD's with its 27 class folders), each gives its class pairs.
#[test]
fn committed_example_specs_check_out() {
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pairs");
    let mut rscd = Vec::new();
    for f in ["dry", "wet", "water"] {
        for m in ["asphalt", "concrete"] {
            for u in ["smooth", "slight", "severe"] {
                rscd.push(format!("{f}_{m}_{u}"));
            }
        }
        rscd.push(format!("{f}_mud"));
        rscd.push(format!("{f}_gravel"));
    }
    rscd.extend(["fresh_snow", "melted_snow", "ice"].map(String::from));
    assert_eq!(rscd.len(), 27);
    for (file, dirs, class_pairs) in [
        ("rellis.toml", vec!["Rellis-3D".to_string()], 6),
        (
            "rugd.toml",
            vec!["RUGD_frames-with-annotations".to_string()],
            4,
        ),
        ("goose.toml", vec!["images/train".to_string()], 1),
        (
            "rscd.toml",
            rscd.iter().map(|l| format!("train/{l}")).collect(),
            36,
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        for d in &dirs {
            std::fs::create_dir_all(tmp.path().join(d)).unwrap();
            if file == "rscd.toml" {
                write_image(&tmp.path().join(d).join("00000.jpg"), 6, 4, 1);
                write_image(&tmp.path().join(d).join("00001.jpg"), 6, 4, 2);
            }
        }
        let spec = tmp.path().join(file);
        std::fs::copy(ex.join(file), &spec).unwrap();
        let o = run(&spec, &["--json", "-q"]);
        assert!(o.status.success(), "{file}: {}", text(&o));
        let s: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(s["totals"]["class_pairs"], class_pairs, "{file}");
    }
}
