//! Run configs as TOML tables: a file (any subset of the fields of
//! `config.toml`), overrides by dotted path (`--set sac.batch_size=128`, and
//! the `set` tables of experiment files), and the field-by-field difference of
//! two configs (what an experiment names when a run's config changed).

use std::path::Path;

use super::config::TrainConfig;
use crate::error::{Result, ServiceError};

fn invalid(m: String) -> ServiceError {
    ServiceError::InvalidArgument(m)
}

/// Reads a config file as a table (its fields are checked by [`from_table`]).
///
/// # Errors
/// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] for TOML that does not parse.
pub fn read_table(path: &Path) -> Result<toml::Table> {
    let text = std::fs::read_to_string(path).map_err(|e| ServiceError::io(path, e))?;
    text.parse()
        .map_err(|e| invalid(format!("parsing {}: {e}", path.display())))
}

/// The default config as a table, to which overrides apply when no file is given.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] (not for the shipped defaults).
pub fn default_table() -> Result<toml::Table> {
    toml::Table::try_from(TrainConfig::default()).map_err(|e| invalid(e.to_string()))
}

/// A `--set` value: a TOML value (`3`, `"x"`, `[0.0, 1.0]`, `true`), or else the text as a string.
pub fn parse_value(text: &str) -> toml::Value {
    format!("v = {text}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.to_string()))
}

/// Sets the dotted `path` of `table` to `value`, creating tables on the way.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an empty key or a path through a non-table.
pub fn set_path(table: &mut toml::Table, path: &str, value: toml::Value) -> Result<()> {
    let mut keys: Vec<&str> = path.split('.').map(str::trim).collect();
    let last = keys
        .pop()
        .filter(|k| !k.is_empty())
        .ok_or_else(|| invalid(format!("empty key in {path:?}")))?;
    let mut cur = table;
    for k in keys {
        cur = cur
            .entry(k)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| invalid(format!("{k} in {path:?} is not a table")))?;
    }
    cur.insert(last.to_string(), value);
    Ok(())
}

/// The leaves of `table` as (dotted path, value): `{ sac = { batch_size = 8 } }`
/// and `{ "sac.batch_size" = 8 }` both give `("sac.batch_size", 8)`, so a set
/// table merges into a config field by field. Arrays are leaves.
pub fn leaves(table: &toml::Table) -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    for (k, v) in table {
        match v {
            toml::Value::Table(t) => {
                out.extend(leaves(t).into_iter().map(|(p, v)| (format!("{k}.{p}"), v)));
            }
            v => out.push((k.clone(), v.clone())),
        }
    }
    out
}

/// A checked config from a table; defaults fill what it leaves out.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for unknown values or a config that does not validate.
pub fn from_table(table: toml::Table) -> Result<TrainConfig> {
    let cfg: TrainConfig = toml::Value::Table(table)
        .try_into()
        .map_err(|e| invalid(format!("config fields: {e}")))?;
    cfg.validate()?;
    Ok(cfg)
}

/// The dotted paths where two configs differ, with both values (`a`, then `b`).
///
/// # Errors
/// [`ServiceError::InvalidArgument`] (a config that does not serialise; none here).
pub fn differences(a: &TrainConfig, b: &TrainConfig) -> Result<Vec<(String, String, String)>> {
    let table = |c: &TrainConfig| toml::Table::try_from(c).map_err(|e| invalid(e.to_string()));
    let (ta, tb) = (leaves(&table(a)?), leaves(&table(b)?));
    let find = |l: &[(String, toml::Value)], k: &str| {
        l.iter()
            .find(|(p, _)| p == k)
            .map_or_else(|| "unset".to_string(), |(_, v)| v.to_string())
    };
    let mut paths: Vec<&String> = ta.iter().chain(&tb).map(|(p, _)| p).collect();
    paths.sort();
    paths.dedup();
    Ok(paths
        .into_iter()
        .filter_map(|p| {
            let (va, vb) = (find(&ta, p), find(&tb, p));
            (va != vb).then(|| (p.clone(), va, vb))
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_and_dotted_sets_merge_field_by_field() {
        let mut t = default_table().unwrap();
        let set: toml::Table = "sac = { batch_size = 8 }\n\"ensemble.members\" = 3\nseed = 4"
            .parse()
            .unwrap();
        for (p, v) in leaves(&set) {
            set_path(&mut t, &p, v).unwrap();
        }
        let cfg = from_table(t).unwrap();
        assert_eq!(cfg.sac.batch_size, 8);
        assert_eq!(cfg.ensemble.members, 3);
        assert_eq!(cfg.seed, 4);
        assert_eq!(
            cfg.sac.gamma,
            TrainConfig::default().sac.gamma,
            "the rest of sac kept"
        );
        let d = differences(&TrainConfig::default(), &cfg).unwrap();
        let names: Vec<&str> = d.iter().map(|(p, _, _)| p.as_str()).collect();
        assert_eq!(names, ["ensemble.members", "sac.batch_size", "seed"]);
        assert_eq!((d[2].1.as_str(), d[2].2.as_str()), ("0", "4"));
    }

    #[test]
    fn values_parse_as_toml_or_else_as_text() {
        assert_eq!(parse_value("3"), toml::Value::Integer(3));
        assert_eq!(
            parse_value("rule-low"),
            toml::Value::String("rule-low".into())
        );
        assert!(parse_value("[0.0, -1.0]").is_array());
        let mut t = toml::Table::new();
        set_path(&mut t, "a", toml::Value::Integer(1)).unwrap();
        assert!(set_path(&mut t, "a.b", toml::Value::Integer(1)).is_err());
        assert!(set_path(&mut t, "", toml::Value::Integer(1)).is_err());
    }
}
