//! One module per subcommand.

pub mod advantage;
pub mod auroc;
pub mod bench;
pub mod dataset;
pub mod embed;
pub mod experiment;
pub mod knn;
pub mod policy;
pub mod reward;
pub mod serve;
pub mod sim;
pub mod sim_eval;
pub mod value;
