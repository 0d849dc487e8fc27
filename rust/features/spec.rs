//! Feature descriptions as plain data: the one place that knows each kind's
//! fields. `KINDS` lists every kind with its fields' types, defaults and
//! meanings; `Feature::to_value` and `Feature::from_value` turn a feature into
//! a map of plain values and back, checking every field. Saved learner files,
//! scenario files and the docs' scenario reference all go through here.
//!
//! Two forms of a description (`Form`): `Saved`, as `to_value` writes it
//! (every field present, a proximity's object under `object`), and
//! `Authored`, a scenario's `[[features]]` table (fields may take their
//! defaults, and the objects are listed under `objects`).

use super::{Feature, FeatureKind};
use crate::error::{Error, Num, Result};
use crate::limits::MAX_FEATURE_NESTING;
use crate::mlp::Mlp;
use nalgebra::{DMatrix, DVector};
use std::borrow::Cow;

/// A plain value: what JSON, TOML and Python's dicts have in common.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bool(bool),
    Number(f64),
    Text(String),
    List(Vec<Value>),
    /// Keys in order (the order `to_value` writes them).
    Map(Vec<(String, Value)>),
    /// Anything else, by what it is ("None", "ndarray"): always refused.
    Other(String),
}

impl std::fmt::Display for Value {
    /// How a refused value is shown in an error message.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Bool(b) => write!(f, "{b}"),
            Value::Number(x) => write!(f, "{}", Num(*x)),
            Value::Text(s) => write!(f, "{s:?}"),
            Value::List(_) => write!(f, "a list"),
            Value::Map(_) => write!(f, "a table"),
            Value::Other(what) => write!(f, "{what}"),
        }
    }
}

/// What a field holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldType {
    Number,
    Flag,
    /// Three numbers [x, y, z].
    Vector3,
    /// One object's name.
    Object,
    /// Two different objects' names.
    ObjectPair,
    /// A network's layers [[W (rows), b], ...].
    Layers,
    /// Two numbers [lo, hi].
    Range,
    /// Another feature's description.
    Feature,
}

impl FieldType {
    pub fn name(self) -> &'static str {
        match self {
            FieldType::Number => "number",
            FieldType::Flag => "boolean",
            FieldType::Vector3 => "array of 3 numbers",
            FieldType::Object => "object name",
            FieldType::ObjectPair => "array of 2 object names",
            FieldType::Layers => "array of [W, b] layers",
            FieldType::Range => "array of 2 numbers",
            FieldType::Feature => "feature",
        }
    }
    /// Objects the field names.
    pub fn objects(self) -> usize {
        match self {
            FieldType::Object => 1,
            FieldType::ObjectPair => 2,
            _ => 0,
        }
    }
}

/// A field's value when an authored description leaves it out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Default {
    Number(f64),
    Flag(bool),
    Vector3([f64; 3]),
}

#[derive(Debug, Clone, Copy)]
pub struct Field {
    pub name: &'static str,
    pub ty: FieldType,
    /// None: required in both forms. Saved descriptions need every field.
    pub default: Option<Default>,
    pub meaning: &'static str,
}

#[derive(Debug, Clone, Copy)]
pub struct Kind {
    pub name: &'static str,
    pub fields: &'static [Field],
    /// Whether a scenario may describe it (learned and shifted features are
    /// made by the robot, not written by hand).
    pub authored: bool,
}

impl Kind {
    /// Objects a feature of this kind refers to.
    pub fn objects(&self) -> usize {
        self.fields.iter().map(|f| f.ty.objects()).sum()
    }
    fn field(&self, name: &str) -> &Field {
        self.fields
            .iter()
            .find(|f| f.name == name)
            .expect("every field read is listed in KINDS")
    }
}

const fn field(name: &'static str, ty: FieldType, default: Option<Default>, meaning: &'static str) -> Field {
    Field {
        name,
        ty,
        default,
        meaning,
    }
}

/// Every kind and its fields, in the order `to_value` writes them.
pub const KINDS: &[Kind] = &[
    Kind {
        name: "proximity",
        authored: true,
        fields: &[
            field(
                "object",
                FieldType::Object,
                None,
                "The object whose centre it measures the distance to.",
            ),
            field(
                "sigma",
                FieldType::Number,
                Some(Default::Number(0.15)),
                "Width of the proximity bump (m).",
            ),
            field(
                "planar",
                FieldType::Flag,
                Some(Default::Flag(false)),
                "Distance in the table's plane only (x, y).",
            ),
        ],
    },
    Kind {
        name: "between",
        authored: true,
        fields: &[
            field(
                "objects",
                FieldType::ObjectPair,
                None,
                "The two objects whose segment it measures the distance to.",
            ),
            field(
                "sigma",
                FieldType::Number,
                Some(Default::Number(0.1)),
                "Width around the segment between the two objects (m).",
            ),
        ],
    },
    Kind {
        name: "height",
        authored: true,
        fields: &[
            field(
                "table_z",
                FieldType::Number,
                Some(Default::Number(0.0)),
                "Height of the table (m): the feature is 0 there.",
            ),
            field(
                "range",
                FieldType::Number,
                Some(Default::Number(0.5)),
                "Height above the table at which the feature reaches 1 (m).",
            ),
        ],
    },
    Kind {
        name: "upright",
        authored: true,
        fields: &[field(
            "axis",
            FieldType::Vector3,
            Some(Default::Vector3([0.0, 0.0, 1.0])),
            "The end-effector axis whose tilt from vertical is measured.",
        )],
    },
    Kind {
        name: "efficiency",
        authored: true,
        fields: &[field(
            "scale",
            FieldType::Number,
            Some(Default::Number(1.0)),
            "Scale of the path-length cost.",
        )],
    },
    Kind {
        name: "learned",
        authored: false,
        fields: &[
            field(
                "layers",
                FieldType::Layers,
                None,
                "The network's layers, W as rows.",
            ),
            field(
                "leaky_slope",
                FieldType::Number,
                None,
                "Slope of the hidden layers' LeakyReLU.",
            ),
            field(
                "output_range",
                FieldType::Range,
                None,
                "Outputs of the head mapped to 0 and 1.",
            ),
            field(
                "softplus",
                FieldType::Flag,
                Some(Default::Flag(false)),
                "A softplus output unit (unclamped) instead of a linear, clamped one.",
            ),
        ],
    },
    Kind {
        name: "shifted",
        authored: false,
        fields: &[
            field("inner", FieldType::Feature, None, "The feature realigned."),
            field(
                "delta",
                FieldType::Vector3,
                None,
                "The end effector's displacement Delta (m).",
            ),
        ],
    },
];

/// The kind called `name`.
pub fn kind(name: &str) -> Option<&'static Kind> {
    KINDS.iter().find(|k| k.name == name)
}

/// How a description was written (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Form {
    Saved,
    Authored,
}

impl FeatureKind {
    /// The kind's name in descriptions.
    pub fn name(&self) -> &'static str {
        match self {
            FeatureKind::Proximity { .. } => "proximity",
            FeatureKind::Height { .. } => "height",
            FeatureKind::Upright { .. } => "upright",
            FeatureKind::Efficiency { .. } => "efficiency",
            FeatureKind::Learned(_) => "learned",
            FeatureKind::Between { .. } => "between",
            FeatureKind::Shifted { .. } => "shifted",
        }
    }
}

fn number(x: f64) -> Value {
    Value::Number(x)
}

fn numbers(xs: &[f64]) -> Value {
    Value::List(xs.iter().copied().map(Value::Number).collect())
}

fn text(s: &str) -> Value {
    Value::Text(s.into())
}

impl Feature {
    /// The saved description: name, kind, then the kind's fields as `KINDS`
    /// lists them.
    pub fn to_value(&self) -> Value {
        let fields = match &self.kind {
            FeatureKind::Proximity {
                object,
                sigma,
                planar,
            } => vec![text(object), number(*sigma), Value::Bool(*planar)],
            FeatureKind::Between { objects, sigma } => vec![
                Value::List(vec![text(&objects[0]), text(&objects[1])]),
                number(*sigma),
            ],
            FeatureKind::Height { table_z, range } => vec![number(*table_z), number(*range)],
            FeatureKind::Upright { axis } => vec![numbers(axis.as_slice())],
            FeatureKind::Efficiency { scale } => vec![number(*scale)],
            FeatureKind::Learned(mlp) => {
                let layers = mlp
                    .layers()
                    .map(|(w, b)| {
                        let rows = (0..w.nrows())
                            .map(|i| Value::List(w.row(i).iter().copied().map(Value::Number).collect()))
                            .collect();
                        Value::List(vec![Value::List(rows), numbers(b.as_slice())])
                    })
                    .collect();
                vec![
                    Value::List(layers),
                    number(mlp.leaky_slope),
                    numbers(&[mlp.out_lo, mlp.out_hi]),
                    Value::Bool(mlp.softplus),
                ]
            }
            FeatureKind::Shifted { inner, delta } => vec![inner.to_value(), numbers(delta.as_slice())],
        };
        let kind = kind(self.kind.name()).expect("every kind is listed in KINDS");
        // One value per field of the table, in its order.
        assert_eq!(
            fields.len(),
            kind.fields.len(),
            "KINDS and to_value disagree on '{}'",
            kind.name
        );
        let mut map = vec![
            ("name".to_string(), text(&self.name)),
            ("kind".to_string(), text(kind.name)),
        ];
        map.extend(kind.fields.iter().map(|f| f.name.to_string()).zip(fields));
        if let FeatureKind::Learned(mlp) = &self.kind {
            // A linear head is written as before heads could be softplus, so
            // files saved then load and save back byte for byte.
            if !mlp.softplus {
                map.retain(|(k, _)| k != "softplus");
            }
        }
        Value::Map(map)
    }

    /// The feature a description gives, every field checked. Errors are
    /// `Error::Field` located at `at.field` (`at` defaults to "feature 'name'").
    pub fn from_value(value: &Value, at: Option<&str>, form: Form) -> Result<Feature> {
        Self::parse(value, at, form, 0)
    }

    fn parse(value: &Value, at: Option<&str>, form: Form, depth: usize) -> Result<Feature> {
        let fail = |at: &str, problem: String| Error::Field {
            at: at.into(),
            problem,
        };
        let Value::Map(map) = value else {
            return Err(fail(
                at.unwrap_or("feature"),
                format!("must be a table, got {value}"),
            ));
        };
        let name = Reader::new(map, at.unwrap_or("feature"), form).text("name")?;
        let at = at.map_or_else(|| format!("feature '{name}'"), String::from);
        let mut r = Reader::new(map, &at, form);
        r.seen.push("name");
        let kind_name = r.text("kind")?;
        let known = |k: &&Kind| form == Form::Saved || k.authored;
        let Some(kind) = KINDS.iter().filter(known).find(|k| k.name == kind_name) else {
            let names: Vec<&str> = KINDS.iter().filter(known).map(|k| k.name).collect();
            return Err(r.fail(
                "kind",
                format!("unknown kind '{kind_name}' (known: {})", names.join(", ")),
            ));
        };
        r.kind = Some(kind);
        if form == Form::Authored {
            r.read_objects(kind, &name)?;
        }
        let feature = match kind.name {
            "proximity" => {
                Feature::proximity(&name, &r.object("object")?, r.number("sigma")?, r.flag("planar")?)
            }
            "between" => {
                let [a, b] = r.object_pair("objects")?;
                Feature::between(&name, &a, &b, r.number("sigma")?)
            }
            "height" => Feature::height(&name, r.number("table_z")?, r.number("range")?),
            "upright" => Feature::upright(&name, r.vector3("axis")?),
            "efficiency" => Feature::efficiency(&name, r.number("scale")?),
            "learned" => {
                let layers = r.layers("layers")?;
                let mut mlp =
                    Mlp::new(layers, r.number("leaky_slope")?).map_err(|e| r.located("layers", e))?;
                let [lo, hi] = r.range("output_range")?;
                mlp.set_normalization(lo, hi)
                    .map_err(|e| r.located("output_range", e))?;
                // Saved before heads could be softplus: a linear one.
                mlp.softplus = r.get("softplus").is_some() && r.flag("softplus")?;
                Feature::learned(&name, mlp)
            }
            "shifted" => {
                if depth >= MAX_FEATURE_NESTING {
                    return Err(fail(
                        &at,
                        format!("shifted features nested deeper than {MAX_FEATURE_NESTING}"),
                    ));
                }
                r.seen.push("inner");
                let inner = match r.get("inner") {
                    Some(v) => Self::parse(v, None, form, depth + 1)?,
                    None => return Err(r.fail("inner", "is required".into())),
                };
                Feature::shifted(&name, inner, r.vector3("delta")?)
            }
            other => unreachable!("kind '{other}' is listed in KINDS but not read"),
        };
        r.done()?;
        // Ranges and relations (sigma positive, two different objects), by the
        // same check a FeatureSet makes, located at the field.
        feature.check().map_err(|e| r.located_at_arg(e))?;
        Ok(feature)
    }
}

/// A description being read: each key read is ticked off, and whatever is
/// left at the end is an unknown field.
struct Reader<'a> {
    map: &'a [(String, Value)],
    at: &'a str,
    form: Form,
    kind: Option<&'static Kind>,
    seen: Vec<&'static str>,
    /// An authored description's `objects`, in order.
    objects: Vec<String>,
}

impl<'a> Reader<'a> {
    fn new(map: &'a [(String, Value)], at: &'a str, form: Form) -> Self {
        Self {
            map,
            at,
            form,
            kind: None,
            seen: Vec::new(),
            objects: Vec::new(),
        }
    }

    fn fail(&self, key: &str, problem: String) -> Error {
        Error::Field {
            at: format!("{}.{key}", self.at),
            problem,
        }
    }

    /// A crate error from building the feature, located at `key`.
    fn located(&self, key: &str, e: Error) -> Error {
        self.fail(key, e.to_string())
    }

    /// A `Feature::check` error, located at the field it names.
    fn located_at_arg(&self, e: Error) -> Error {
        match e {
            Error::Value { arg, problem } => self.fail(arg, problem),
            Error::NonFinite { arg } => self.fail(arg, "must be finite".into()),
            other => other,
        }
    }

    fn get(&self, key: &str) -> Option<&'a Value> {
        self.map.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// The value of `key`, or its default (authored form) as a value.
    fn value(&mut self, key: &'static str) -> Result<Cow<'a, Value>> {
        self.seen.push(key);
        if let Some(v) = self.get(key) {
            return Ok(Cow::Borrowed(v));
        }
        let default = match (self.form, self.kind) {
            (Form::Authored, Some(kind)) => kind.field(key).default,
            _ => None,
        };
        Ok(Cow::Owned(match default {
            Some(Default::Number(x)) => Value::Number(x),
            Some(Default::Flag(b)) => Value::Bool(b),
            Some(Default::Vector3(v)) => numbers(&v),
            None => return Err(self.fail(key, "is required".into())),
        }))
    }

    fn text(&mut self, key: &'static str) -> Result<String> {
        let v = self.value(key)?;
        self.name_at(key, &v)
    }

    fn number(&mut self, key: &'static str) -> Result<f64> {
        let v = self.value(key)?;
        self.as_number(key, &v)
    }

    fn as_number(&self, key: &str, v: &Value) -> Result<f64> {
        match v {
            Value::Number(x) if x.is_finite() => Ok(*x),
            Value::Number(x) => Err(self.fail(key, format!("must be finite, got {}", Num(*x)))),
            v => Err(self.fail(key, format!("must be a number, got {v}"))),
        }
    }

    fn flag(&mut self, key: &'static str) -> Result<bool> {
        match *self.value(key)? {
            Value::Bool(b) => Ok(b),
            ref v => Err(self.fail(key, format!("must be true or false, got {v}"))),
        }
    }

    /// A list of numbers (of `n` when given).
    fn numbers_at(&self, key: &str, v: &Value, n: Option<usize>) -> Result<Vec<f64>> {
        let Value::List(items) = v else {
            return Err(self.fail(key, format!("must be a list of numbers, got {v}")));
        };
        if let Some(n) = n {
            if items.len() != n {
                return Err(self.fail(key, format!("must have {n} entries, got {}", items.len())));
            }
        }
        items
            .iter()
            .enumerate()
            .map(|(i, x)| self.as_number(&format!("{key}[{i}]"), x))
            .collect()
    }

    fn vector3(&mut self, key: &'static str) -> Result<[f64; 3]> {
        let v = self.value(key)?;
        let xs = self.numbers_at(key, &v, Some(3))?;
        Ok([xs[0], xs[1], xs[2]])
    }

    fn range(&mut self, key: &'static str) -> Result<[f64; 2]> {
        let v = self.value(key)?;
        let xs = self.numbers_at(key, &v, Some(2))?;
        Ok([xs[0], xs[1]])
    }

    fn layers(&mut self, key: &'static str) -> Result<Vec<(DMatrix<f64>, DVector<f64>)>> {
        let v = self.value(key)?;
        let Value::List(layers) = &*v else {
            return Err(self.fail(key, format!("must be a list of [W, b] layers, got {v}")));
        };
        let mut out = Vec::with_capacity(layers.len());
        for (i, layer) in layers.iter().enumerate() {
            let (w, b) = match layer {
                Value::List(pair) if pair.len() == 2 => (&pair[0], &pair[1]),
                other => {
                    return Err(self.fail(
                        &format!("{key}[{i}]"),
                        format!("must be a pair [W, b], got {other}"),
                    ))
                }
            };
            let at_w = format!("{key}[{i}].W");
            let rows = match w {
                Value::List(rows) => rows
                    .iter()
                    .enumerate()
                    .map(|(j, r)| self.numbers_at(&format!("{at_w}[{j}]"), r, None))
                    .collect::<Result<Vec<_>>>()?,
                other => return Err(self.fail(&at_w, format!("must be a list of rows, got {other}"))),
            };
            let width = rows.first().map_or(0, Vec::len);
            if width == 0 || rows.iter().any(|r| r.len() != width) {
                return Err(self.fail(&at_w, "must be a non-empty list of rows of one length".into()));
            }
            let b = self.numbers_at(&format!("{key}[{i}].b"), b, None)?;
            let flat: Vec<f64> = rows.concat();
            out.push((
                DMatrix::from_row_slice(rows.len(), width, &flat),
                DVector::from_vec(b),
            ));
        }
        Ok(out)
    }

    fn name_at(&self, key: &str, v: &Value) -> Result<String> {
        match v {
            Value::Text(s) if !s.is_empty() => Ok(s.clone()),
            v => Err(self.fail(key, format!("must be a non-empty string, got {v}"))),
        }
    }

    /// An authored description names its objects in one list, `objects`.
    fn read_objects(&mut self, kind: &Kind, name: &str) -> Result<()> {
        self.seen.push("objects");
        let listed = match self.get("objects") {
            None => Vec::new(),
            Some(Value::List(items)) => items
                .iter()
                .map(|v| self.name_at("objects", v))
                .collect::<Result<Vec<_>>>()?,
            Some(v) => return Err(self.fail("objects", format!("must be a list of object names, got {v}"))),
        };
        let want = kind.objects();
        if listed.len() != want {
            let count = ["no objects", "exactly one object", "exactly two objects"][want];
            return Err(self.fail(
                "objects",
                format!("{} feature '{name}' needs {count}, got {listed:?}", kind.name),
            ));
        }
        self.objects = listed;
        Ok(())
    }

    fn object(&mut self, key: &'static str) -> Result<String> {
        if self.form == Form::Authored {
            return Ok(self.objects[0].clone());
        }
        let v = self.value(key)?;
        self.name_at(key, &v)
    }

    fn object_pair(&mut self, key: &'static str) -> Result<[String; 2]> {
        if self.form == Form::Authored {
            return Ok([self.objects[0].clone(), self.objects[1].clone()]);
        }
        let v = self.value(key)?;
        match &*v {
            Value::List(items) if items.len() == 2 => {
                Ok([self.name_at(key, &items[0])?, self.name_at(key, &items[1])?])
            }
            v => Err(self.fail(key, format!("must be a list of 2 object names, got {v}"))),
        }
    }

    fn done(&self) -> Result<()> {
        let mut known: Vec<&str> = self.seen.clone();
        known.sort_unstable();
        known.dedup();
        match self.map.iter().find(|(k, _)| !known.contains(&k.as_str())) {
            None => Ok(()),
            Some((unknown, _)) => Err(Error::Field {
                at: self.at.into(),
                problem: format!("unknown field '{unknown}' (known fields: {})", known.join(", ")),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::tests::all_kinds;
    use crate::test_support::panda;

    fn map(pairs: &[(&str, Value)]) -> Value {
        Value::Map(pairs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect())
    }

    fn problem(v: &Value, form: Form) -> String {
        Feature::from_value(v, None, form).unwrap_err().to_string()
    }

    #[test]
    fn every_kind_round_trips_through_its_description() {
        let fs = all_kinds(&panda());
        for f in fs.features() {
            let back = Feature::from_value(&f.to_value(), None, Form::Saved).unwrap();
            assert_eq!(back.to_value(), f.to_value(), "{}", f.name);
        }
        // Every kind of the table is one a feature has, and the other way round.
        let mut seen: Vec<&str> = fs.features().iter().map(|f| f.kind.name()).collect();
        seen.sort_unstable();
        seen.dedup();
        let mut listed: Vec<&str> = KINDS.iter().map(|k| k.name).collect();
        listed.sort_unstable();
        assert_eq!(seen, listed);
    }

    #[test]
    fn an_authored_description_takes_defaults_and_lists_its_objects() {
        let d = map(&[
            ("name", text("near")),
            ("kind", text("proximity")),
            ("objects", Value::List(vec![text("vase")])),
        ]);
        let f = Feature::from_value(&d, Some("features[0]"), Form::Authored).unwrap();
        assert_eq!(
            f.to_value(),
            Feature::proximity("near", "vase", 0.15, false).to_value()
        );
        let two = map(&[
            ("name", text("b")),
            ("kind", text("between")),
            ("objects", Value::List(vec![text("a"), text("a")])),
        ]);
        let e = Feature::from_value(&two, Some("features[1]"), Form::Authored).unwrap_err();
        assert_eq!(e.to_string(), "features[1].objects: needs two different objects");
        // Learned features are not written by hand.
        let learned = map(&[("name", text("l")), ("kind", text("learned"))]);
        assert!(problem(&learned, Form::Authored).contains("unknown kind 'learned'"));
    }

    #[test]
    fn errors_name_the_field_and_the_problem() {
        let good = Feature::proximity("p", "vase", 0.1, false).to_value();
        let with = |key: &str, v: Value| {
            let Value::Map(mut m) = good.clone() else {
                unreachable!()
            };
            match m.iter_mut().find(|(k, _)| k == key) {
                Some(entry) => entry.1 = v,
                None => m.push((key.into(), v)),
            }
            Value::Map(m)
        };
        let without = |key: &str| {
            let Value::Map(mut m) = good.clone() else {
                unreachable!()
            };
            m.retain(|(k, _)| k != key);
            Value::Map(m)
        };
        let cases = [
            (with("kind", text("telepathy")), "feature 'p'.kind: unknown kind 'telepathy' (known: proximity, between, height, upright, efficiency, learned, shifted)"),
            (without("sigma"), "feature 'p'.sigma: is required"),
            (with("sigma", text("0.1")), "feature 'p'.sigma: must be a number, got \"0.1\""),
            (with("sigma", Value::Number(f64::NAN)), "feature 'p'.sigma: must be finite, got NaN"),
            (with("sigma", Value::Number(-0.1)), "feature 'p'.sigma: must be between 1e-6 and 1e6, got -0.1"),
            (with("planar", text("yes")), "feature 'p'.planar: must be true or false, got \"yes\""),
            (with("width", Value::Number(2.0)), "feature 'p': unknown field 'width' (known fields: kind, name, object, planar, sigma)"),
            (Value::Number(7.0), "feature: must be a table, got 7"),
        ];
        for (v, want) in cases {
            assert_eq!(problem(&v, Form::Saved), want);
        }
    }

    #[test]
    fn deep_nesting_is_refused() {
        let mut v = Feature::height("h", 0.0, 1.0).to_value();
        for i in 0..=MAX_FEATURE_NESTING {
            v = map(&[
                ("name", text(&format!("s{i}"))),
                ("kind", text("shifted")),
                ("inner", v),
                ("delta", numbers(&[0.0, 0.0, 0.0])),
            ]);
        }
        assert!(problem(&v, Form::Saved).contains("nested deeper than 64"));
    }
}
