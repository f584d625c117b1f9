//! One module per subcommand.

pub mod auroc;
pub mod bench;
pub mod dataset;
pub mod embed;
pub mod experiment;
pub mod knn;
pub mod policy;
pub mod serve;
pub mod sim;
pub mod sim_eval;
