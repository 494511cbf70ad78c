//! Module paths of float parameters, as `burn::store` names them: one traversal for the
//! optimiser's groups, the weight average and the checkpoints that leave out pretrained
//! tensors.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;

/// One float parameter of a module.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamInfo {
    /// `.`-joined module path, e.g. `blocks.0.attn.qkv.weight`.
    pub path: String,
    pub shape: Vec<usize>,
    pub id: ParamId,
    /// Whether the parameter's gradient is kept (false for frozen parameters).
    pub require_grad: bool,
}

/// The path stack every traversal here shares: `enter_module` pushes the field name (or
/// the index for Vec / tuple / array containers, the variant for enums), exactly as
/// burn-store's collector does with `skip_enum_variants = false`.
#[derive(Debug, Default)]
pub struct PathStack(Vec<String>);

impl PathStack {
    /// Enters a module (a field name, an index or an enum variant).
    pub fn enter(&mut self, name: &str) {
        self.0.push(name.to_string());
    }
    /// Leaves the current module.
    pub fn exit(&mut self) {
        self.0.pop();
    }
    /// The `.`-joined path of the current module.
    pub fn path(&self) -> String {
        self.0.join(".")
    }
}

struct Lister {
    stack: PathStack,
    out: Vec<ParamInfo>,
}

impl ModuleVisitor for Lister {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.stack.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push(ParamInfo {
            path: self.stack.path(),
            shape: param.lazy_shape().to_vec(),
            id: param.id,
            require_grad: param.is_require_grad(),
        });
    }
}

/// Every float parameter of `module` in traversal order, with its store path.
pub fn param_paths<M: Module>(module: &M) -> Vec<ParamInfo> {
    let mut lister = Lister { stack: PathStack::default(), out: Vec::new() };
    module.visit(&mut lister);
    lister.out
}

/// Whether `prefix` selects `path`: the empty prefix selects everything, otherwise the
/// prefix must be `path` itself or a whole leading run of its `.`-separated components
/// (`"head"` selects `head.proj.weight`, not `header.weight`; a trailing `.` is ignored).
pub fn path_matches_prefix(path: &str, prefix: &str) -> bool {
    let prefix = prefix.strip_suffix('.').unwrap_or(prefix);
    if prefix.is_empty() {
        return true;
    }
    match path.strip_prefix(prefix) {
        Some(rest) => rest.is_empty() || rest.starts_with('.'),
        None => false,
    }
}
