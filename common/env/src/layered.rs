//! Layered TOML configuration: a preset, a file over it, and `key=value` overrides over both.
//!
//! Every configuration type in the project is loaded the same way: the preset is serialised to a
//! TOML table, the user's tables are merged into it key by key, the result is deserialised with
//! unknown fields refused, and then validated. A file therefore only names what it changes, and
//! a misspelt key is an error rather than a silent default.

use toml::{Table, Value};

use crate::error::ConfigError;

/// Merges `overlay` into `base`: tables merge recursively, every other value replaces.
pub fn merge(base: &mut Table, overlay: Table) {
    for (key, value) in overlay {
        match (base.get_mut(&key), value) {
            (Some(Value::Table(b)), Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

/// Applies one `dotted.key=value` override to `table`. The value is read as TOML (`3e-4`,
/// `true`, `[1, 2]`, `"text"`); a bare word that is not valid TOML is taken as a string, so
/// `--set run_name=x` works without quotes.
pub fn apply_override(table: &mut Table, spec: &str) -> Result<(), ConfigError> {
    let (key, raw) = spec.split_once('=').ok_or_else(|| ConfigError::Override {
        spec: spec.to_owned(),
        message: "expected key=value".to_owned(),
    })?;
    let key = key.trim();
    if key.is_empty() || key.split('.').any(str::is_empty) {
        return Err(ConfigError::Override {
            spec: spec.to_owned(),
            message: "empty key".to_owned(),
        });
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| Value::String(raw.to_owned())),
        Err(_) => Value::String(raw.to_owned()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or(key);
    let mut node = table;
    for part in parts {
        let entry = node
            .entry(part.to_owned())
            .or_insert_with(|| Value::Table(Table::new()));
        node = match entry {
            Value::Table(t) => t,
            _ => {
                return Err(ConfigError::Override {
                    spec: spec.to_owned(),
                    message: format!("`{part}` is a value, not a section"),
                })
            }
        };
    }
    node.insert(last.to_owned(), value);
    Ok(())
}

/// Parses TOML text into a table, with the parser's message (line, column, key) on failure.
pub fn parse_table(text: &str) -> Result<Table, ConfigError> {
    text.parse::<Table>().map_err(|e| ConfigError::Parse {
        message: e.to_string(),
    })
}

/// Reads a TOML file into a table.
pub fn read_table(path: &std::path::Path) -> Result<Table, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse_table(&text).map_err(|e| match e {
        ConfigError::Parse { message } => ConfigError::Parse {
            message: format!("{}: {message}", path.display()),
        },
        other => other,
    })
}

/// Serialises a configuration value to a TOML table (the preset layer).
pub fn to_table<T: serde::Serialize>(value: &T) -> Result<Table, ConfigError> {
    match Value::try_from(value) {
        Ok(Value::Table(t)) => Ok(t),
        Ok(_) => Err(ConfigError::Parse {
            message: "configuration does not serialise to a table".to_owned(),
        }),
        Err(e) => Err(ConfigError::Parse {
            message: e.to_string(),
        }),
    }
}

/// Deserialises a merged table, refusing unknown fields with their names.
pub fn from_table<T: serde::de::DeserializeOwned>(table: Table) -> Result<T, ConfigError> {
    Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            message: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_is_recursive_and_overrides_scalars() {
        let mut base = parse_table("a = 1\n[s]\nx = 1\ny = 2\n").expect("toml");
        merge(&mut base, parse_table("[s]\ny = 3\n").expect("toml"));
        assert_eq!(base["a"].as_integer(), Some(1));
        assert_eq!(base["s"]["x"].as_integer(), Some(1));
        assert_eq!(base["s"]["y"].as_integer(), Some(3));
    }

    #[test]
    fn overrides_parse_toml_values_and_bare_words() {
        let mut t = Table::new();
        apply_override(&mut t, "ppo.lr=3e-4").expect("float");
        apply_override(&mut t, "run_name=my-run").expect("bare word");
        apply_override(&mut t, "obs.h = [1, 2]").expect("array");
        assert_eq!(t["ppo"]["lr"].as_float(), Some(3e-4));
        assert_eq!(t["run_name"].as_str(), Some("my-run"));
        assert_eq!(t["obs"]["h"].as_array().map(Vec::len), Some(2));
        let err = apply_override(&mut t, "no_equals").expect_err("must refuse");
        assert!(err.to_string().contains("key=value"), "{err}");
        let err = apply_override(&mut t, "run_name.x=1").expect_err("must refuse");
        assert!(err.to_string().contains("not a section"), "{err}");
    }
}
