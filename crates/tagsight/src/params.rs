//! Parameters by name: every parameter struct of the pipeline can be listed, read and set by flat
//! names (`decimate`, `threshold_tile_size`, `decode_min_contrast`, ...), so that the bindings expose
//! all of them to Python from the Rust defaults — no default is written anywhere else.
//!
//! A struct declares its fields once with [`named_params!`]; nested parameter structs are flattened
//! under a prefix (the stage's name).

use crate::error::{invalid, Result};

/// A parameter's value, as it crosses to Python.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    /// A switch.
    Bool(bool),
    /// A count or an integer level.
    Int(i64),
    /// A real number.
    Float(f64),
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Bool(b) => write!(f, "{b}"),
            Value::Int(i) => write!(f, "{i}"),
            Value::Float(x) => write!(f, "{x}"),
        }
    }
}

/// One named parameter: its flat name and its documentation (the field's doc comment).
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    /// Flat name, e.g. `threshold_tile_size`.
    pub name: String,
    /// What it does, from the Rust documentation of the field.
    pub doc: &'static str,
}

/// A field type that converts to and from [`Value`].
pub trait ParamType: Sized {
    /// The value of `self`.
    fn to_value(&self) -> Value;
    /// Parses a value for the parameter `name` (integers are accepted for reals; ranges checked).
    fn from_value(name: &str, v: Value) -> Result<Self>;
}

impl ParamType for bool {
    fn to_value(&self) -> Value {
        Value::Bool(*self)
    }
    fn from_value(name: &str, v: Value) -> Result<Self> {
        match v {
            Value::Bool(b) => Ok(b),
            other => invalid(format!("{name} must be True or False, not {other}")),
        }
    }
}

impl ParamType for f64 {
    fn to_value(&self) -> Value {
        Value::Float(*self)
    }
    fn from_value(name: &str, v: Value) -> Result<Self> {
        match v {
            Value::Float(x) if x.is_finite() => Ok(x),
            Value::Int(i) => Ok(i as f64),
            other => invalid(format!("{name} must be a finite number, not {other}")),
        }
    }
}

macro_rules! int_param {
    ($($t:ty),*) => {$(
        impl ParamType for $t {
            fn to_value(&self) -> Value {
                Value::Int(*self as i64)
            }
            fn from_value(name: &str, v: Value) -> Result<Self> {
                match v {
                    Value::Int(i) => <$t>::try_from(i).or_else(|_| {
                        invalid(format!("{name} must be an integer in {}..={}, not {i}", <$t>::MIN, <$t>::MAX))
                    }),
                    other => invalid(format!("{name} must be an integer, not {other}")),
                }
            }
        }
    )*};
}
int_param!(usize, u8, u32, i32);

/// A parameter struct addressable by flat names. Implemented by [`params!`](crate::params!).
pub trait Named: Default {
    /// Every parameter, in declaration order (nested structs flattened under their field's name).
    fn fields() -> Vec<Field>;
    /// The value of parameter `name`, `None` if there is no such parameter.
    fn get(&self, name: &str) -> Option<Value>;
    /// Sets parameter `name`; an error names the parameter and what it accepts. Unknown names are an
    /// error listing the known ones.
    fn set(&mut self, name: &str, v: Value) -> Result<()>;

    /// Every (name, value) pair.
    fn values(&self) -> Vec<(String, Value)> {
        Self::fields().into_iter().map(|f| (f.name.clone(), self.get(&f.name).expect("listed field"))).collect()
    }

    /// The defaults with the given parameters set.
    fn from_values<'a>(values: impl IntoIterator<Item = (&'a str, Value)>) -> Result<Self> {
        let mut p = Self::default();
        for (name, v) in values {
            p.set(name, v)?;
        }
        Ok(p)
    }
}

/// The error for an unknown parameter name of `T`.
pub fn unknown<T: Named>(name: &str) -> crate::Error {
    let known: Vec<String> = T::fields().into_iter().map(|f| f.name).collect();
    crate::Error::Invalid(format!("unknown parameter {name:?}; the parameters are: {}", known.join(", ")))
}

/// How a field of a parameter struct flattens into named parameters: a leaf value is one parameter
/// named like the field; a nested parameter struct contributes its parameters prefixed by the field's
/// name. Implemented for the leaf types here and for every struct declared with [`params!`](crate::params!).
pub trait Flatten {
    /// The parameters this field contributes, for the field `name` documented by `doc`.
    fn flat_fields(name: &str, doc: &'static str) -> Vec<Field>;
    /// The value of the parameter `rest` of this field ("" for a leaf).
    fn flat_get(&self, rest: &str) -> Option<Value>;
    /// Sets the parameter `full` (`rest` within this field; "" for a leaf); `None` if there is none.
    fn flat_set(&mut self, full: &str, rest: &str, v: Value) -> Option<Result<()>>;
}

impl<T: ParamType> Flatten for T {
    fn flat_fields(name: &str, doc: &'static str) -> Vec<Field> {
        vec![Field { name: name.to_string(), doc }]
    }
    fn flat_get(&self, rest: &str) -> Option<Value> {
        rest.is_empty().then(|| self.to_value())
    }
    fn flat_set(&mut self, full: &str, rest: &str, v: Value) -> Option<Result<()>> {
        if !rest.is_empty() {
            return None;
        }
        Some(T::from_value(full, v).map(|x| *self = x))
    }
}

/// Declares a parameter struct: the struct with its documented fields, its `Default` (the values given
/// after `=`: the one place each default is written) and its [`Named`] implementation. Fields whose
/// type is another such struct follow a `;`, marked `nested`: their parameters are flattened under the
/// field's name (`threshold_tile_size`) and their defaults are that struct's.
///
/// ```ignore
/// params! {
///     /// Parameters of the search.
///     pub struct SearchParams {
///         /// Tile side (px).
///         tile: usize = 3,
///         ;
///         /// The quad stage.
///         nested quad: QuadParams,
///     }
/// }
/// ```
#[macro_export]
macro_rules! params {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $( $(#[doc = $doc:expr])* $f:ident : $t:ty = $default:expr, )*
            $( ; $( $(#[doc = $ndoc:expr])* nested $nf:ident : $nt:ty, )* )?
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Debug, PartialEq)]
        pub struct $name {
            $( $(#[doc = $doc])* pub $f : $t, )*
            $($( $(#[doc = $ndoc])* pub $nf : $nt, )*)?
        }

        impl Default for $name {
            fn default() -> Self {
                Self { $( $f : $default, )* $($( $nf : <$nt>::default(), )*)? }
            }
        }

        impl $crate::params::Named for $name {
            fn fields() -> Vec<$crate::params::Field> {
                #[allow(unused_mut)]
                let mut out = Vec::new();
                $( out.extend(<$t as $crate::params::Flatten>::flat_fields(
                    stringify!($f), concat!($($doc, "\n",)* "").trim())); )*
                $($(
                    for fld in <$nt as $crate::params::Named>::fields() {
                        out.push($crate::params::Field { name: format!("{}_{}", stringify!($nf), fld.name), doc: fld.doc });
                    }
                )*)?
                out
            }
            fn get(&self, name: &str) -> Option<$crate::params::Value> {
                $( if name == stringify!($f) {
                    return $crate::params::Flatten::flat_get(&self.$f, "");
                } )*
                $($(
                    if let Some(rest) = name.strip_prefix(concat!(stringify!($nf), "_")) {
                        if let Some(v) = $crate::params::Named::get(&self.$nf, rest) {
                            return Some(v);
                        }
                    }
                )*)?
                None
            }
            fn set(&mut self, name: &str, v: $crate::params::Value) -> $crate::Result<()> {
                $( if name == stringify!($f) {
                    return $crate::params::Flatten::flat_set(&mut self.$f, name, "", v).expect("leaf");
                } )*
                $($(
                    if let Some(rest) = name.strip_prefix(concat!(stringify!($nf), "_")) {
                        if $crate::params::Named::get(&self.$nf, rest).is_some() {
                            return $crate::params::Named::set(&mut self.$nf, rest, v)
                                .map_err(|e| $crate::Error::Invalid(e.to_string().replacen(rest, name, 1)));
                        }
                    }
                )*)?
                let _ = v;
                Err($crate::params::unknown::<Self>(name))
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    crate::params! {
        /// Inner.
        pub struct Inner {
            /// a size
            size: usize = 3,
            /// a level
            level: f64 = 0.5,
        }
    }

    crate::params! {
        /// Outer.
        pub struct Outer {
            /// a switch
            on: bool = false,
            ;
            /// the inner stage
            nested stage: Inner,
        }
    }

    #[test]
    fn flat_names_round_trip() {
        let names: Vec<String> = Outer::fields().into_iter().map(|f| f.name).collect();
        assert_eq!(names, ["on", "stage_size", "stage_level"]);
        assert_eq!(Outer::fields()[1].doc, "a size");
        let mut p = Outer::default();
        p.set("stage_size", Value::Int(7)).unwrap();
        p.set("stage_level", Value::Int(2)).unwrap();
        p.set("on", Value::Bool(true)).unwrap();
        assert_eq!(p, Outer { on: true, stage: Inner { size: 7, level: 2.0 } });
        assert_eq!(p.get("stage_size"), Some(Value::Int(7)));
        let q = Outer::from_values(p.values().iter().map(|(n, v)| (n.as_str(), *v))).unwrap();
        assert_eq!(p, q);
        let e = p.set("stage_sise", Value::Int(1)).unwrap_err().to_string();
        assert!(e.contains("stage_sise") && e.contains("stage_size"), "{e}");
        let e = p.set("stage_size", Value::Int(-1)).unwrap_err().to_string();
        assert!(e.starts_with("stage_size must be an integer"), "{e}");
        assert!(p.set("on", Value::Int(1)).is_err());
        assert!(p.set("stage_level", Value::Float(f64::NAN)).is_err());
    }
}
