//! The libtorch-free build's answer to the commands that learn: they take any arguments and
//! say in one line what to use instead.

/// The arguments of `train` and `trainer` in this build: anything.
#[derive(clap::Args, Debug)]
pub struct NoTorchArgs {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    _ignored: Vec<String>,
}

/// What the libtorch-free build says for `command`.
pub fn needs_libtorch(command: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "`rtrl {command}` learns, and this rtrl was built without libtorch (the play side): \
         train with an rtrl built with the default features (`./x build`), or train remotely \
         with `rtrl trainer` on such a machine and `rtrl worker` here"
    )
}
