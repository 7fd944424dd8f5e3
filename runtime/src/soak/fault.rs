//! The faults a soak injects, by kind.

use anyhow::{Context, Result};

/// The faults a soak injects (module docs: how each is made and judged).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum FaultKind {
    Kill,
    Stop,
    Loan,
    Stale,
    ReadOnly,
    Clock,
    Malformed,
}

impl FaultKind {
    pub(super) const ALL: [FaultKind; 7] = [
        FaultKind::Kill,
        FaultKind::Stop,
        FaultKind::Loan,
        FaultKind::Stale,
        FaultKind::ReadOnly,
        FaultKind::Clock,
        FaultKind::Malformed,
    ];

    /// The name `--faults` takes and the report gives.
    pub(super) fn as_str(self) -> &'static str {
        match self {
            FaultKind::Kill => "kill",
            FaultKind::Stop => "stop",
            FaultKind::Loan => "loan",
            FaultKind::Stale => "stale",
            FaultKind::ReadOnly => "readonly",
            FaultKind::Clock => "clock",
            FaultKind::Malformed => "malformed",
        }
    }

    /// `--faults`: `all` or names separated by commas.
    pub(super) fn parse_list(spec: &str) -> Result<Vec<FaultKind>> {
        if spec == "all" {
            return Ok(Self::ALL.to_vec());
        }
        let names = || Self::ALL.map(FaultKind::as_str).join(", ");
        spec.split(',')
            .map(|k| {
                Self::ALL
                    .into_iter()
                    .find(|x| x.as_str() == k.trim())
                    .with_context(|| format!("--faults: unknown fault {k:?} (faults: all, {})", names()))
            })
            .collect()
    }
}

impl std::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--faults all` is every kind, a list keeps its order, an unknown name is refused with
    /// the names there are, and each kind reports under the name `--faults` takes.
    #[test]
    fn fault_lists_parse_and_name_their_kinds() {
        assert_eq!(FaultKind::parse_list("all").unwrap(), FaultKind::ALL.to_vec());
        assert_eq!(FaultKind::parse_list("stop, kill").unwrap(), vec![FaultKind::Stop, FaultKind::Kill]);
        let e = FaultKind::parse_list("kill,flod").unwrap_err().to_string();
        assert!(e.contains("\"flod\"") && e.contains("malformed"), "{e}");
        for k in FaultKind::ALL {
            assert_eq!(serde_json::to_value(k).unwrap(), k.as_str());
            assert_eq!(FaultKind::parse_list(k.as_str()).unwrap(), vec![k]);
        }
    }
}
