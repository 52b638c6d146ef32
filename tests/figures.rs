//! Every figure the README's Status and `docs/results/*.md` quote stands in a generated block
//! that matches the committed JSON it cites (`hexgait report --docs`; docs/results/protocol.md).

use std::path::{Path, PathBuf};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn documents() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md")];
    let results = root().join("docs/results");
    let mut md: Vec<PathBuf> = std::fs::read_dir(&results)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    md.sort();
    files.extend(md);
    files
}

#[test]
fn every_figure_block_of_the_readme_and_the_results_matches_its_json() {
    let mut stale = Vec::new();
    let mut blocks = 0;
    for f in documents() {
        let text = std::fs::read_to_string(&f).unwrap();
        blocks += hexgait::doc_blocks::blocks(&text).unwrap().len();
        stale.extend(hexgait::doc_blocks::check(root(), &f).unwrap());
    }
    assert!(blocks > 0, "the README's Status must cite its JSON");
    assert!(
        stale.is_empty(),
        "run `hexgait report --docs README.md docs/results/*.md`: {stale:#?}"
    );
}

#[test]
fn the_readme_status_quotes_percentages_only_inside_generated_blocks() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let start = text
        .find("\n## Status")
        .expect("the README has a Status section");
    let end = text[start + 1..]
        .find("\n## ")
        .map_or(text.len(), |i| start + 1 + i);
    let status = &text[start..end];
    let mut outside = String::new();
    let mut at = 0;
    for b in hexgait::doc_blocks::blocks(status).unwrap() {
        outside.push_str(&status[at..b.body.start]);
        at = b.body.end;
    }
    outside.push_str(&status[at..]);
    let bad: Vec<&str> = outside
        .lines()
        .filter(|l| {
            let b = l.as_bytes();
            (1..b.len()).any(|i| b[i] == b'%' && b[i - 1].is_ascii_digit())
        })
        .collect();
    assert!(
        bad.is_empty(),
        "figures outside a generated block of the Status: {bad:#?}"
    );
}
