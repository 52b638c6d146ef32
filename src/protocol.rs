//! The three sets of fields of `docs/results/protocol.md`: training families stay below the
//! tuning set, settings are chosen on the tuning set, and reported figures come from the
//! reporting set, which chose nothing.

/// The reporting set's first E3 field seed and pair seed (docs/results/protocol.md): fields
/// `REPORT_FIELD_SEED..REPORT_FIELD_SEED + 100` and pair seed [`REPORT_PAIR_SEED`] are for
/// reported figures only; no setting is chosen on them and no training family reaches them.
pub const REPORT_FIELD_SEED: u64 = 30_001;
/// The reporting set's pair seed.
pub const REPORT_PAIR_SEED: u64 = 21;
/// The tuning set's first field seed (A/B choices of settings, pair seed [`TUNE_PAIR_SEED`];
/// docs/results/protocol.md).
pub const TUNE_FIELD_SEED: u64 = 20_001;
/// The tuning set's pair seed.
pub const TUNE_PAIR_SEED: u64 = 11;
/// Training families stay below the tuning set's first seed, so that neither set shares a
/// layout with them.
pub const TRAIN_SEEDS_BELOW: u64 = TUNE_FIELD_SEED;

#[cfg(test)]
mod tests {
    use super::*;

    /// `1234` as the table writes it: `1 234`.
    fn spaced(n: u64) -> String {
        let digits = n.to_string();
        let mut out = String::new();
        for (i, c) in digits.chars().enumerate() {
            if i > 0 && (digits.len() - i).is_multiple_of(3) {
                out.push(' ');
            }
            out.push(c);
        }
        out
    }

    #[test]
    fn the_protocol_table_gives_these_seeds() {
        let doc = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/results/protocol.md"),
        )
        .unwrap();
        let row = |set: &str| {
            doc.lines()
                .find(|l| l.starts_with(&format!("| **{set}** |")))
                .unwrap_or_else(|| panic!("no row for the {set} set"))
                .to_string()
        };
        let tuning = row("tuning");
        let reporting = row("reporting");
        let training = row("training");
        assert!(
            tuning.contains(&format!("| {} - ", spaced(TUNE_FIELD_SEED)))
                && tuning.contains(&format!("| {TUNE_PAIR_SEED} |"))
                && tuning.contains(&format!(
                    "--field-seed {TUNE_FIELD_SEED} --pair-seed {TUNE_PAIR_SEED}"
                )),
            "{tuning}"
        );
        assert!(
            reporting.contains(&format!("| {} - ", spaced(REPORT_FIELD_SEED)))
                && reporting.contains(&format!("| {REPORT_PAIR_SEED} |"))
                && reporting.contains(&format!(
                    "--field-seed {REPORT_FIELD_SEED} --pair-seed {REPORT_PAIR_SEED}"
                )),
            "{reporting}"
        );
        assert!(
            training.contains(&format!("- {} (", spaced(TRAIN_SEEDS_BELOW - 1)))
                && training.contains(&format!("reaches {}", spaced(TRAIN_SEEDS_BELOW))),
            "{training}"
        );
    }
}
