//! One module per subcommand.

pub mod advantage;
pub mod auroc;
pub mod bench;
pub mod dataset;
pub mod experiment;
pub mod knn;
pub mod reward;
pub mod serve;
pub mod sim;
pub mod sim_eval;
