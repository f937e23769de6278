//! The `travpro pairs` spec: TOML read with serde (`deny_unknown_fields`, so an unknown key is an
//! error that names it), then checked into a [`Spec`] before any image or label map is read.

use super::relations::{parse_rule, Rule};
use anyhow::{anyhow, bail, Context, Result};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Component, Path, PathBuf};

/// What a pixel whose value no class names is in the non-ground masks (never in a region).
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Unlabelled {
    #[default]
    Nonground,
    Ground,
}

/// `select`: every image, or the even- or odd-indexed ones of the sorted path list.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Half {
    #[default]
    All,
    Even,
    Odd,
}

impl Half {
    pub fn keeps(self, index: usize) -> bool {
        match self {
            Half::All => true,
            Half::Even => index.is_multiple_of(2),
            Half::Odd => !index.is_multiple_of(2),
        }
    }
}

/// A class's pixel values: gray/16-bit/palette ids, or RGB colours; a list is their union.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Values {
    Ids(Vec<u16>),
    Colors(Vec<[u8; 3]>),
}

#[derive(Clone, Debug)]
pub struct Class {
    pub name: String,
    pub values: Values,
}

/// One piece of a label template: text, `{dir}` or `{stem}`.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Piece {
    Text(String),
    Dir,
    Stem,
}

/// `label = "…/{dir}/{stem}.png"`: where an image's label map is, relative to the root.
#[derive(Clone, Debug)]
pub struct Template {
    pieces: Vec<Piece>,
}

impl Template {
    fn parse(s: &str) -> Result<Template> {
        let mut pieces = Vec::new();
        let mut rest = s;
        while let Some(open) = rest.find(['{', '}']) {
            if rest.as_bytes()[open] == b'}' {
                bail!("a '}}' without its '{{'");
            }
            let close = rest[open..]
                .find('}')
                .map(|c| open + c)
                .ok_or_else(|| anyhow!("a '{{' without its '}}'"))?;
            if open > 0 {
                pieces.push(Piece::Text(rest[..open].to_string()));
            }
            pieces.push(match &rest[open + 1..close] {
                "dir" => Piece::Dir,
                "stem" => Piece::Stem,
                other => bail!("unknown placeholder {{{other}}} (there are {{dir}} and {{stem}})"),
            });
            rest = &rest[close + 1..];
        }
        if !rest.is_empty() {
            pieces.push(Piece::Text(rest.to_string()));
        }
        if !pieces.contains(&Piece::Stem) {
            bail!("it has no {{stem}}: every image would share one label map");
        }
        Ok(Template { pieces })
    }

    /// The label map of the image in folder `dir` (below `images`, "" at its top) named `stem`.
    pub fn apply(&self, dir: &str, stem: &str) -> String {
        let mut s = String::new();
        for p in &self.pieces {
            match p {
                Piece::Text(t) => s.push_str(t),
                Piece::Dir => s.push_str(dir),
                Piece::Stem => s.push_str(stem),
            }
        }
        // `{dir}/x` with an empty {dir} is `x`
        s.split('/')
            .filter(|c| !c.is_empty() && *c != ".")
            .collect::<Vec<_>>()
            .join("/")
    }
}

#[derive(Clone, Debug)]
pub struct Semantic {
    pub label: Template,
    pub image_suffix: String,
    /// sorted by name
    pub classes: Vec<Class>,
    /// per class: merged into the non-ground masks
    pub nonground: Vec<bool>,
    pub cross_image: bool,
}

impl Semantic {
    pub fn class_index(&self, name: &str) -> Option<usize> {
        self.classes.iter().position(|c| c.name == name)
    }
    pub fn colors(&self) -> bool {
        matches!(
            self.classes.first(),
            Some(Class {
                values: Values::Colors(_),
                ..
            })
        )
    }
}

#[derive(Clone, Debug)]
pub enum Kind {
    Semantic(Semantic),
    ImageLabels,
}

#[derive(Clone, Debug)]
pub struct Source {
    pub name: String,
    /// the folder walked, relative to the root, `/`-separated ("" = the root)
    pub images: String,
    /// lower case, without the dot
    pub extensions: Vec<String>,
    pub select: Half,
    pub relations: Vec<Rule>,
    pub kind: Kind,
}

impl Source {
    pub fn kind_name(&self) -> &'static str {
        match self.kind {
            Kind::Semantic(_) => "semantic",
            Kind::ImageLabels => "image_labels",
        }
    }
}

#[derive(Clone, Debug)]
pub struct Spec {
    /// the spec file as given
    pub path: PathBuf,
    /// the dataset root R: every path read or written is relative to it
    pub root: PathBuf,
    pub seed: u64,
    pub per_class_pair: u64,
    pub min_region: f64,
    pub unlabelled: Unlabelled,
    /// semantic sources first, then image-label sources, each in the spec's order
    pub sources: Vec<Source>,
    /// FNV-1a 64 of the spec file's bytes
    pub hash: u64,
}

/// The most pairs one class pair may ask for (the paper samples 150 and 2,000), so that no spec
/// asks for an allocation it cannot get.
pub const MAX_PER_CLASS_PAIR: u64 = 1_000_000;

/// Whether `n` pairs per class pair are within 1 ..= [`MAX_PER_CLASS_PAIR`].
fn check_count(n: u64, what: &str) -> Result<()> {
    if !(1..=MAX_PER_CLASS_PAIR).contains(&n) {
        bail!("{what}per_class_pair = {n} is outside travpro's bound 1..={MAX_PER_CLASS_PAIR}");
    }
    Ok(())
}

// ------------------------------------------------------------------ the TOML form

fn default_per_class_pair() -> u64 {
    150
}
fn default_min_region() -> f64 {
    0.005
}
fn yes() -> bool {
    true
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    #[serde(default)]
    seed: u64,
    #[serde(default = "default_per_class_pair")]
    per_class_pair: u64,
    #[serde(default = "default_min_region")]
    min_region: f64,
    #[serde(default)]
    unlabelled: Unlabelled,
    root: Option<String>,
    #[serde(default)]
    semantic: Vec<RawSemantic>,
    #[serde(default)]
    image_labels: Vec<RawImageLabels>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSemantic {
    name: String,
    images: String,
    label: String,
    #[serde(default)]
    image_suffix: String,
    extensions: Option<Vec<String>>,
    classes: Option<BTreeMap<String, IdList>>,
    colors: Option<BTreeMap<String, ColorList>>,
    #[serde(default)]
    nonground: Vec<String>,
    #[serde(default)]
    relations: Vec<RawRelation>,
    #[serde(default = "yes")]
    cross_image: bool,
    #[serde(default)]
    select: Half,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImageLabels {
    name: String,
    images: String,
    extensions: Option<Vec<String>>,
    #[serde(default)]
    relations: Vec<RawRelation>,
    #[serde(default)]
    select: Half,
}

/// A relation: `"A, B > C"`, or `{ rule = "A > C", name = "…", per_class_pair = N }`.
struct RawRelation {
    rule: String,
    name: Option<String>,
    per_class_pair: Option<u64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RelationTable {
    rule: String,
    name: Option<String>,
    per_class_pair: Option<u64>,
}

impl<'de> Deserialize<'de> for RawRelation {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawRelation;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a rule \"A, B > C\" or a table { rule = \"…\", name = \"…\", per_class_pair = N }")
            }
            fn visit_str<E: de::Error>(self, s: &str) -> std::result::Result<RawRelation, E> {
                Ok(RawRelation {
                    rule: s.to_string(),
                    name: None,
                    per_class_pair: None,
                })
            }
            fn visit_map<M: MapAccess<'de>>(
                self,
                m: M,
            ) -> std::result::Result<RawRelation, M::Error> {
                let t = RelationTable::deserialize(de::value::MapAccessDeserializer::new(m))?;
                Ok(RawRelation {
                    rule: t.rule,
                    name: t.name,
                    per_class_pair: t.per_class_pair,
                })
            }
        }
        d.deserialize_any(V)
    }
}

/// A class's ids: `3` or `[19, 25]`.
struct IdList(Vec<u16>);

impl<'de> Deserialize<'de> for IdList {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Clone, Copy)]
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = IdList;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a label value 0..=65535 or a list of them")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> std::result::Result<IdList, E> {
                u16::try_from(v)
                    .map(|v| IdList(vec![v]))
                    .map_err(|_| E::custom(format!("label value {v} is outside 0..=65535")))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> std::result::Result<IdList, E> {
                self.visit_i64(i64::try_from(v).unwrap_or(-1))
            }
            fn visit_seq<S: SeqAccess<'de>>(
                self,
                mut s: S,
            ) -> std::result::Result<IdList, S::Error> {
                let mut out = Vec::new();
                while let Some(v) = s.next_element::<i64>()? {
                    out.push(self.visit_i64::<S::Error>(v)?.0[0]);
                }
                if out.is_empty() {
                    return Err(de::Error::custom("an empty list of label values"));
                }
                Ok(IdList(out))
            }
        }
        d.deserialize_any(V)
    }
}

/// A class's colours: `[0, 102, 0]` or `[[0, 102, 0], [0, 103, 0]]`.
struct ColorList(Vec<[u8; 3]>);

#[derive(Deserialize)]
#[serde(untagged)]
enum ColorItem {
    Channel(i64),
    Color(Vec<i64>),
}

fn rgb<E: de::Error>(c: &[i64]) -> std::result::Result<[u8; 3], E> {
    if c.len() != 3 || c.iter().any(|&x| !(0..=255).contains(&x)) {
        return Err(E::custom(format!(
            "a colour is [r, g, b] with channels 0..=255, found {c:?}"
        )));
    }
    Ok([c[0] as u8, c[1] as u8, c[2] as u8])
}

impl<'de> Deserialize<'de> for ColorList {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let items = Vec::<ColorItem>::deserialize(d)?;
        let channels: Vec<i64> = items
            .iter()
            .filter_map(|i| match i {
                ColorItem::Channel(c) => Some(*c),
                ColorItem::Color(_) => None,
            })
            .collect();
        if channels.len() == items.len() {
            return Ok(ColorList(vec![rgb(&channels)?]));
        }
        if !channels.is_empty() {
            return Err(de::Error::custom(
                "a colour is [r, g, b], several are [[r, g, b], …]: not both in one list",
            ));
        }
        let out = items
            .iter()
            .map(|i| match i {
                ColorItem::Color(c) => rgb(c),
                ColorItem::Channel(_) => unreachable!(),
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        if out.is_empty() {
            return Err(de::Error::custom("an empty list of colours"));
        }
        Ok(ColorList(out))
    }
}

// ------------------------------------------------------------------ checks

/// `p` relative to the root, `/`-separated, without `.`; refused when it leaves the root.
pub fn inside_root(p: &str, what: &str) -> Result<String> {
    let path = Path::new(p);
    if path.is_absolute() {
        bail!("{what} = {p:?}: give a path relative to the root (the spec's folder or `root`)");
    }
    let mut parts: Vec<String> = Vec::new();
    for c in path.components() {
        match c {
            Component::Normal(n) => parts.push(n.to_string_lossy().into_owned()),
            Component::CurDir => {}
            _ => bail!("{what} = {p:?} leaves the root: every path is relative to it with no `..`"),
        }
    }
    Ok(parts.join("/"))
}

/// A name used in relations: not empty, no `,` or `>`, no surrounding spaces.
fn check_class_name(name: &str, source: &str) -> Result<()> {
    if name.is_empty() || name.trim() != name || name.contains([',', '>']) {
        bail!("{source}: class name {name:?} must be non-empty, without ',' or '>' or surrounding spaces");
    }
    Ok(())
}

fn extensions(given: Option<Vec<String>>, source: &str) -> Result<Vec<String>> {
    let list = given.unwrap_or_else(|| {
        crate::pipeline::inputs::IMAGE_EXTENSIONS
            .iter()
            .map(|e| e.to_string())
            .collect()
    });
    if list.is_empty() {
        bail!("{source}: extensions is an empty list");
    }
    Ok(list
        .into_iter()
        .map(|e| e.trim_start_matches('.').to_ascii_lowercase())
        .collect())
}

fn classes(raw: &RawSemantic, source: &str) -> Result<Vec<Class>> {
    let classes: Vec<Class> = match (&raw.classes, &raw.colors) {
        (Some(_), Some(_)) => bail!(
            "{source}: give either `classes` (label values) or `colors` (RGB label maps), not both"
        ),
        (None, None) => bail!("{source}: no `classes` (label values) or `colors` (RGB label maps)"),
        (Some(c), None) => c
            .iter()
            .map(|(n, v)| Class {
                name: n.clone(),
                values: Values::Ids(v.0.clone()),
            })
            .collect(),
        (None, Some(c)) => c
            .iter()
            .map(|(n, v)| Class {
                name: n.clone(),
                values: Values::Colors(v.0.clone()),
            })
            .collect(),
    };
    if classes.is_empty() {
        bail!("{source}: the class table is empty");
    }
    // every value names at most one class, so a pixel is in at most one region
    let mut owner: BTreeMap<String, &str> = BTreeMap::new();
    for c in &classes {
        check_class_name(&c.name, source)?;
        let keys: Vec<String> = match &c.values {
            Values::Ids(v) => v.iter().map(|x| x.to_string()).collect(),
            Values::Colors(v) => v.iter().map(|x| format!("{x:?}")).collect(),
        };
        for k in keys {
            if let Some(prev) = owner.insert(k.clone(), &c.name) {
                if prev != c.name {
                    bail!(
                        "{source}: value {k} is in two classes, {prev} and {}",
                        c.name
                    );
                }
            }
        }
    }
    Ok(classes)
}

fn rules(raw: Vec<RawRelation>, source: &str) -> Result<Vec<Rule>> {
    let mut names = BTreeSet::new();
    raw.into_iter()
        .map(|r| {
            let (left, right) =
                parse_rule(&r.rule).with_context(|| format!("{source}: relation {:?}", r.rule))?;
            if let Some(n) = &r.name {
                if n.is_empty() {
                    bail!("{source}: relation {:?}: an empty name", r.rule);
                }
                if !names.insert(n.clone()) {
                    bail!("{source}: two relations are named {n:?}");
                }
            }
            if let Some(n) = r.per_class_pair {
                check_count(n, &format!("{source}: relation {:?}: ", r.rule))?;
            }
            Ok(Rule {
                text: r.rule,
                name: r.name,
                per_class_pair: r.per_class_pair,
                left,
                right,
            })
        })
        .collect()
}

fn semantic(raw: RawSemantic) -> Result<Source> {
    let source = format!("semantic {:?}", raw.name);
    let label = Template::parse(&raw.label)
        .with_context(|| format!("{source}: label = {:?}", raw.label))?;
    inside_root(&label.apply("d", "s"), &format!("{source}: label"))?;
    let classes = classes(&raw, &source)?;
    let mut nonground = vec![false; classes.len()];
    for n in &raw.nonground {
        let i = classes
            .iter()
            .position(|c| &c.name == n)
            .ok_or_else(|| anyhow!("{source}: nonground: {n:?} is not one of its classes"))?;
        nonground[i] = true;
    }
    if raw.image_suffix.contains('/') {
        bail!("{source}: image_suffix {:?} holds a '/'", raw.image_suffix);
    }
    Ok(Source {
        images: inside_root(&raw.images, &format!("{source}: images"))?,
        extensions: extensions(raw.extensions, &source)?,
        select: raw.select,
        relations: rules(raw.relations, &source)?,
        kind: Kind::Semantic(Semantic {
            label,
            image_suffix: raw.image_suffix,
            classes,
            nonground,
            cross_image: raw.cross_image,
        }),
        name: raw.name,
    })
}

fn image_labels(raw: RawImageLabels) -> Result<Source> {
    let source = format!("image_labels {:?}", raw.name);
    Ok(Source {
        images: inside_root(&raw.images, &format!("{source}: images"))?,
        extensions: extensions(raw.extensions, &source)?,
        select: raw.select,
        relations: rules(raw.relations, &source)?,
        kind: Kind::ImageLabels,
        name: raw.name,
    })
}

/// Parses and checks the spec text (`path` names it and gives the root). Nothing is read but it.
pub fn parse(text: &str, path: &Path) -> Result<Spec> {
    let raw: RawSpec = toml::from_str(text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let ctx = || path.display().to_string();
    if !(raw.min_region.is_finite() && (0.0..=1.0).contains(&raw.min_region)) {
        bail!(
            "{}: min_region = {} must be within 0..=1",
            ctx(),
            raw.min_region
        );
    }
    check_count(raw.per_class_pair, &format!("{}: ", ctx()))?;
    // `pairs.toml` alone: its folder is the current one
    let folder = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let root = match &raw.root {
        Some(r) => folder.join(r),
        None => folder,
    };
    let mut sources = Vec::new();
    for s in raw.semantic {
        sources.push(semantic(s).with_context(ctx)?);
    }
    for s in raw.image_labels {
        sources.push(image_labels(s).with_context(ctx)?);
    }
    if sources.is_empty() {
        bail!("{}: no [[semantic]] or [[image_labels]] source", ctx());
    }
    let mut names = BTreeSet::new();
    for s in &sources {
        if s.name.is_empty() {
            bail!("{}: a source with an empty name", ctx());
        }
        if !names.insert(s.name.clone()) {
            bail!("{}: two sources are named {:?}", ctx(), s.name);
        }
    }
    Ok(Spec {
        path: path.to_path_buf(),
        root,
        seed: raw.seed,
        per_class_pair: raw.per_class_pair,
        min_region: raw.min_region,
        unlabelled: raw.unlabelled,
        sources,
        hash: crate::seed::fnv1a64_bytes(text.as_bytes()),
    })
}

/// Reads and checks a spec file.
pub fn read(path: &Path) -> Result<Spec> {
    let bytes =
        std::fs::read(path).with_context(|| format!("{}: cannot read the spec", path.display()))?;
    let text =
        String::from_utf8(bytes).map_err(|_| anyhow!("{}: not UTF-8 text", path.display()))?;
    parse(&text, path)
}
