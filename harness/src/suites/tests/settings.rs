//! The settings tables of every suite: the reference doc and their names.

use crate::suites::registry;

#[test]
fn docs_settings_reference_is_the_tables() {
    let committed = include_str!("../../../../docs/settings.md");
    let generated = registry().settings_reference();
    assert!(
        committed == generated,
        "docs/settings.md differs from the settings tables: regenerate it with \
         `./flowdistill settings > docs/settings.md`"
    );
    for d in crate::core::settings::LEARNING.iter().chain(registry().all().iter().flat_map(|s| s.settings()))
    {
        assert!(generated.contains(&format!("| `{}` |", d.name)), "the reference lacks `{}`", d.name);
    }
}

#[test]
fn no_setting_name_collides_with_a_key_column_or_another_row() {
    for s in registry().all() {
        let mut names: Vec<&str> =
            crate::core::settings::LEARNING.iter().chain(s.settings()).map(|d| d.name).collect();
        for n in &names {
            assert!(!crate::core::tables::KEY_COLUMNS.contains(n), "{}: `{n}` is a key column", s.name());
        }
        let len = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), len, "{}: a setting is defined twice", s.name());
    }
}

/// Every declared key (`Key::new("name")` with its type) names a row of its table, the
/// learning rows for `core/settings.rs` and its suite's for `suites/<suite>/mod.rs`, and its
/// type reads the row's kind; keys are declared nowhere else, and no code outside the
/// settings module looks a setting up by a string.
#[test]
fn every_key_names_a_row_of_its_kind_and_no_code_looks_up_by_string() {
    use crate::core::settings::{Kind, LEARNING, Read, SettingDef};
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let fits = |ty: &str, kind: Kind| match ty {
        "usize" => <usize as Read>::fits(kind),
        "f64" => <f64 as Read>::fits(kind),
        "bool" => <bool as Read>::fits(kind),
        "&'static str" => <&'static str as Read>::fits(kind),
        other => panic!("a key of type {other}"),
    };
    let mut tables: Vec<(std::path::PathBuf, &[SettingDef])> = vec![(src.join("core/settings.rs"), LEARNING)];
    for s in registry().all() {
        tables.push((src.join("suites").join(s.name()).join("mod.rs"), s.settings()));
    }
    let mut declared = 0;
    for (file, rows) in &tables {
        let text = std::fs::read_to_string(file).unwrap();
        for line in text.lines().filter(|l| l.contains("Key::new(\"")) {
            let ty = line
                .split("Key<")
                .nth(1)
                .and_then(|t| t.split(">").next())
                .unwrap_or_else(|| panic!("{}: a key without its type: {line}", file.display()));
            let name = line.split("Key::new(\"").nth(1).and_then(|t| t.split('"').next()).unwrap();
            let row = rows.iter().find(|d| d.name == name);
            let row =
                row.unwrap_or_else(|| panic!("{}: key {name} is not a row of its table", file.display()));
            assert!(
                fits(ty, row.kind),
                "{}: key {name} reads as {ty}, its row is {:?}",
                file.display(),
                row.kind
            );
            declared += 1;
        }
        for d in rows.iter() {
            assert!(
                text.contains(&format!("Key::new(\"{}\")", d.name)),
                "{}: row {} has no key",
                file.display(),
                d.name
            );
        }
    }
    assert_eq!(declared, tables.iter().map(|t| t.1.len()).sum::<usize>());
    let mut stack = vec![src.clone()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            if p.extension().is_none_or(|x| x != "rs") || tables.iter().any(|t| t.0 == p) {
                continue;
            }
            let text = std::fs::read_to_string(&p).unwrap();
            for (i, l) in text.lines().enumerate() {
                let found = l.contains("Key::new(\"") || l.contains(".values().get(\"");
                assert!(!found || p.ends_with("suites/tests/settings.rs"), "{}:{}: {l}", p.display(), i + 1);
            }
        }
    }
}
