//! The settings tables of every suite: the reference doc and their names.

use crate::suites::registry;

#[test]
fn docs_settings_reference_is_the_tables() {
    let committed = include_str!("../../../../docs/settings.md");
    let generated = crate::core::settings::reference(&registry());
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
            assert!(!crate::core::archive::KEY_COLUMNS.contains(n), "{}: `{n}` is a key column", s.name());
        }
        let len = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), len, "{}: a setting is defined twice", s.name());
    }
}
