//! The five stages by name: what the supervisor starts, what deploy files configure, what the
//! status files and logs are called. A leaf of the runtime.

/// One of the pipeline's stage processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum StageName {
    Ingest,
    Depth,
    Refine,
    Infer,
    Average,
}

impl StageName {
    /// Start order: every subscriber exists before the stage that feeds it.
    pub const START_ORDER: [StageName; 5] =
        [StageName::Average, StageName::Infer, StageName::Refine, StageName::Depth, StageName::Ingest];

    /// The name on the command line (`dstcalib <stage>`), in deploy files (`[stages.<stage>]`),
    /// of the status file and log (`status/<stage>.json|log`) and of the iceoryx2 node.
    pub fn as_str(self) -> &'static str {
        match self {
            StageName::Ingest => "ingest",
            StageName::Depth => "depth",
            StageName::Refine => "refine",
            StageName::Infer => "infer",
            StageName::Average => "average",
        }
    }

    /// The stage called `name`, if there is one.
    pub fn parse(name: &str) -> Option<Self> {
        Self::START_ORDER.into_iter().find(|s| s.as_str() == name)
    }

    /// Every stage's name, in start order, for messages (`average, infer, ...`).
    pub fn list() -> String {
        Self::START_ORDER.map(StageName::as_str).join(", ")
    }
}

impl std::fmt::Display for StageName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stage's name parses back to it, and the stage processes' subcommands carry the
    /// same names (a renamed subcommand the supervisor would start by the old name).
    #[test]
    fn names_round_trip_and_match_the_stage_subcommands() {
        use clap::CommandFactory;
        let cmd = crate::stage::StageLine::command();
        let subcommands: Vec<&str> = cmd.get_subcommands().map(|c| c.get_name()).collect();
        for s in StageName::START_ORDER {
            assert_eq!(StageName::parse(s.as_str()), Some(s));
            assert!(subcommands.contains(&s.as_str()), "no `dstcalib {s}` subcommand in {subcommands:?}");
        }
        assert_eq!(subcommands.len(), StageName::START_ORDER.len());
        assert_eq!(StageName::parse("averge"), None);
    }
}
