//! Merge policies: which frontiers count as bad, from the annotators' labels (docs: labels CSV).

/// One annotator's (or an adjudicator's) judgement of a frontier. Spelt `bad` / `not_bad`
/// everywhere: CSV, JSON (serde), the database (mapped once, in `store`), the pages.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Label {
    /// Irrelevant to the question, or no new information.
    Bad,
    /// Worth exploring.
    NotBad,
}

impl Label {
    /// Parses the CSV / API spelling, `bad` or `not_bad`.
    ///
    /// ```
    /// use ptp_calib::calib::policy::Label;
    /// assert_eq!(Label::parse("bad"), Some(Label::Bad));
    /// assert_eq!(Label::parse("not_bad"), Some(Label::NotBad));
    /// assert_eq!(Label::parse("Bad"), None);
    /// ```
    pub fn parse(s: &str) -> Option<Label> {
        match s {
            "bad" => Some(Label::Bad),
            "not_bad" => Some(Label::NotBad),
            _ => None,
        }
    }

    /// The CSV / API spelling.
    ///
    /// ```
    /// # use ptp_calib::calib::policy::Label;
    /// assert_eq!(Label::NotBad.as_str(), "not_bad");
    /// ```
    pub fn as_str(self) -> &'static str {
        match self {
            Label::Bad => "bad",
            Label::NotBad => "not_bad",
        }
    }

    /// True for [`Label::Bad`].
    ///
    /// ```
    /// # use ptp_calib::calib::policy::Label;
    /// assert!(Label::Bad.is_bad() && !Label::NotBad.is_bad());
    /// ```
    pub fn is_bad(self) -> bool {
        self == Label::Bad
    }

    /// The opposite label (used by the noise ablation).
    ///
    /// ```
    /// # use ptp_calib::calib::policy::Label;
    /// assert_eq!(Label::Bad.inverted(), Label::NotBad);
    /// ```
    pub fn inverted(self) -> Label {
        match self {
            Label::Bad => Label::NotBad,
            Label::NotBad => Label::Bad,
        }
    }
}

impl std::fmt::Display for Label {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How annotators' labels merge into one final label per frontier. Parsed from its name
/// ([`std::str::FromStr`]), which is how the command line reads `--policy` too.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum Policy {
    /// Bad when at least two annotators labelled it and all said bad (the default).
    #[default]
    Both,
    /// Bad when at least one annotator said bad.
    Either,
    /// An adjudicator's decision where one exists, else the unanimous label of at least two.
    Adjudicated,
}

impl Policy {
    /// Every policy, in the order they are offered.
    pub const ALL: [Policy; 3] = [Policy::Both, Policy::Either, Policy::Adjudicated];

    /// The policy's name as written in artifacts and on the command line.
    ///
    /// ```
    /// # use ptp_calib::calib::policy::Policy;
    /// assert_eq!(Policy::Adjudicated.as_str(), "adjudicated");
    /// ```
    pub fn as_str(self) -> &'static str {
        match self {
            Policy::Both => "both",
            Policy::Either => "either",
            Policy::Adjudicated => "adjudicated",
        }
    }

    /// The final label of a frontier under this policy, or `None` when the policy gives it none
    /// (the frontier is then *not labelled under the policy* and enters no pool or judgement).
    ///
    /// ```
    /// use ptp_calib::calib::policy::{Label::*, Policy};
    /// assert_eq!(Policy::Both.final_label(&[Bad, Bad], None), Some(Bad));
    /// assert_eq!(Policy::Both.final_label(&[Bad, NotBad], None), Some(NotBad));
    /// assert_eq!(Policy::Both.final_label(&[Bad], None), None);
    /// assert_eq!(Policy::Either.final_label(&[NotBad, Bad], None), Some(Bad));
    /// assert_eq!(Policy::Either.final_label(&[NotBad], None), Some(NotBad));
    /// assert_eq!(Policy::Adjudicated.final_label(&[Bad, NotBad], Some(NotBad)), Some(NotBad));
    /// assert_eq!(Policy::Adjudicated.final_label(&[Bad, NotBad], None), None);
    /// assert_eq!(Policy::Adjudicated.final_label(&[Bad, Bad], None), Some(Bad));
    /// ```
    pub fn final_label(self, labels: &[Label], adjudication: Option<Label>) -> Option<Label> {
        match self {
            Policy::Both => (labels.len() >= 2).then(|| {
                if labels.iter().all(|l| l.is_bad()) {
                    Label::Bad
                } else {
                    Label::NotBad
                }
            }),
            Policy::Either => (!labels.is_empty()).then(|| {
                if labels.iter().any(|l| l.is_bad()) {
                    Label::Bad
                } else {
                    Label::NotBad
                }
            }),
            Policy::Adjudicated => adjudication.or_else(|| {
                (labels.len() >= 2 && labels.iter().all(|l| *l == labels[0])).then(|| labels[0])
            }),
        }
    }
}

impl std::fmt::Display for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "both" => Ok(Policy::Both),
            "either" => Ok(Policy::Either),
            "adjudicated" => Ok(Policy::Adjudicated),
            _ => Err(format!(
                "policy must be both, either or adjudicated, got {s:?}"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Label::*;
    use super::*;

    #[test]
    fn three_annotators() {
        assert_eq!(Policy::Both.final_label(&[Bad, Bad, Bad], None), Some(Bad));
        assert_eq!(
            Policy::Both.final_label(&[Bad, Bad, NotBad], None),
            Some(NotBad)
        );
        assert_eq!(
            Policy::Adjudicated.final_label(&[Bad, Bad, NotBad], None),
            None
        );
        assert_eq!(Policy::Either.final_label(&[], None), None);
        // An adjudication without any annotator label still decides.
        assert_eq!(Policy::Adjudicated.final_label(&[], Some(Bad)), Some(Bad));
        // Other policies ignore adjudications.
        assert_eq!(
            Policy::Both.final_label(&[Bad, NotBad], Some(Bad)),
            Some(NotBad)
        );
    }
}
