//! Splits by object instance.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Split of the clips of held-out categories and objects.
pub const SPLIT_UNSEEN: &str = "unseen";

/// How objects are split into `train`, `val`, `test` and [`SPLIT_UNSEEN`].
///
/// Every clip of one object goes to the same split, decided by the object id alone: a
/// held-out category or object is `unseen`; otherwise `u` = the first 8 bytes of
/// SHA-256(`salt` + `:` + object id) as a fraction of 2⁶⁴ gives `test` below `test_percent`,
/// `val` below `test_percent + val_percent`, `train` above. Adding takes or objects never
/// moves a clip to another split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitOptions {
    /// Share of objects in `val`, percent.
    pub val_percent: f64,
    /// Share of objects in `test`, percent.
    pub test_percent: f64,
    /// Categories whose every object is `unseen`.
    pub held_out_categories: Vec<String>,
    /// Objects that are `unseen`.
    pub held_out_objects: Vec<String>,
    /// Salt of the hash (a new salt draws a new split).
    pub salt: String,
}

impl Default for SplitOptions {
    fn default() -> Self {
        Self {
            val_percent: 10.0,
            test_percent: 20.0,
            held_out_categories: Vec::new(),
            held_out_objects: Vec::new(),
            salt: "pokenet-split-v1".into(),
        }
    }
}

impl SplitOptions {
    /// The split of an object.
    #[must_use]
    pub fn split_of(&self, category: &str, object_id: &str) -> &'static str {
        if self.held_out_categories.iter().any(|c| c == category)
            || self.held_out_objects.iter().any(|o| o == object_id)
        {
            return SPLIT_UNSEEN;
        }
        let h = Sha256::digest(format!("{}:{object_id}", self.salt).as_bytes());
        let mut first = [0u8; 8];
        first.copy_from_slice(&h[..8]);
        let u = u64::from_be_bytes(first) as f64 / 2f64.powi(64) * 100.0;
        if u < self.test_percent {
            "test"
        } else if u < self.test_percent + self.val_percent {
            "val"
        } else {
            "train"
        }
    }

    /// The rule in words (for the manifest and the card).
    #[must_use]
    pub fn rule(&self) -> String {
        format!(
            "by object instance: held-out categories {:?} and objects {:?} are `{SPLIT_UNSEEN}`; every other object goes by u = SHA-256(\"{}:\" + object_id)[0..8] / 2^64: test if u < {}%, val if u < {}%, else train",
            self.held_out_categories,
            self.held_out_objects,
            self.salt,
            self.test_percent,
            self.test_percent + self.val_percent
        )
    }

    /// Checks the percentages.
    pub fn validate(&self) -> Result<(), crate::CorpusError> {
        let ok = |p: f64| (0.0..=100.0).contains(&p);
        if !ok(self.val_percent)
            || !ok(self.test_percent)
            || self.val_percent + self.test_percent > 100.0
        {
            return Err(crate::CorpusError::Settings(format!(
                "split percentages val {} and test {} must be in 0..100 and add up to at most 100",
                self.val_percent, self.test_percent
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_depends_on_the_object_alone_and_follows_the_shares() {
        let s = SplitOptions::default();
        let ids: Vec<String> = (0..2000).map(|i| format!("microwave-{i:04}")).collect();
        let first: Vec<&str> = ids.iter().map(|id| s.split_of("microwave", id)).collect();
        // The same object always gets the same split, whatever else is in the corpus.
        let again: Vec<&str> = ids
            .iter()
            .rev()
            .map(|id| s.split_of("microwave", id))
            .collect();
        assert!(first.iter().eq(again.iter().rev()));
        let share = |name: &str| first.iter().filter(|&&x| x == name).count() as f64 / 20.0;
        assert!((share("test") - 20.0).abs() < 3.0, "{}", share("test"));
        assert!((share("val") - 10.0).abs() < 3.0, "{}", share("val"));
        let held = SplitOptions {
            held_out_categories: vec!["fridge".into()],
            held_out_objects: vec!["microwave-0003".into()],
            ..SplitOptions::default()
        };
        assert_eq!(held.split_of("fridge", "fridge-0001"), SPLIT_UNSEEN);
        assert_eq!(held.split_of("microwave", "microwave-0003"), SPLIT_UNSEEN);
        assert_eq!(
            held.split_of("microwave", "microwave-0004"),
            s.split_of("microwave", "microwave-0004")
        );
    }
}
