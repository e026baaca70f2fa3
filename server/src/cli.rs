//! Arguments shared by several subcommands.

use clap::ValueEnum;

/// Which environment a subcommand works on.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum EnvKind {
    /// The rapier driving scenes.
    Driving,
    /// gymnasium's Pendulum-v1.
    Pendulum,
}
