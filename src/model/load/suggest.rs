//! "Did you mean": the known name nearest a mistyped one.

/// The candidate nearest `name` by edit distance, if near enough to be a slip (one edit
/// in three characters, at least one): `dem` is `demo`, `x` is nothing. Of two as near,
/// the one that agrees with `name` longer from the start (`pi05random` is one edit from
/// both `pi0-random` and `pi05-random`: the latter).
pub fn closest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let most = (name.chars().count() / 3).max(1);
    let common = |c: &str| {
        name.chars()
            .zip(c.chars())
            .take_while(|(a, b)| a == b)
            .count()
    };
    candidates
        .into_iter()
        .map(|c| (edit_distance(name, c), std::cmp::Reverse(common(c)), c))
        .filter(|(d, _, _)| *d <= most)
        .min_by_key(|(d, prefix, _)| (*d, *prefix))
        .map(|(_, _, c)| c)
}

/// Levenshtein distance: the fewest insertions, deletions and substitutions of characters
/// that turn `a` into `b`, one row of the table at a time.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let substitute = diagonal + usize::from(ca != *cb);
            diagonal = row[j + 1];
            row[j + 1] = substitute.min(row[j] + 1).min(row[j + 1] + 1);
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distances() {
        for (a, b, d) in [
            ("", "", 0),
            ("demo", "demo", 0),
            ("dem", "demo", 1),
            ("kitten", "sitting", 3),
            ("", "tiny", 4),
            ("pi0random", "pi0-random", 1),
            ("smlal", "small", 2),
        ] {
            assert_eq!(edit_distance(a, b), d, "{a} -> {b}");
            assert_eq!(edit_distance(b, a), d, "{b} -> {a}");
        }
    }

    #[test]
    fn only_a_near_name_is_suggested() {
        assert_eq!(closest("dem", ["tiny", "demo"]), Some("demo"));
        assert_eq!(
            closest("pi05random", ["pi05-random", "pi0-random"]),
            Some("pi05-random")
        );
        assert_eq!(
            closest("pi05random", ["pi0-random", "pi05-random"]),
            Some("pi05-random")
        );
        assert_eq!(closest("x", ["tiny", "demo"]), None);
        assert_eq!(closest("/models/pi0", ["tiny", "small"]), None);
    }
}
