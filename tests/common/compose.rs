//! `docker/compose.yaml` read as `docker compose` reads it (its anchors and `<<` merges
//! resolved), with `docker/Dockerfile`'s entrypoint and environment beneath each service:
//! what a container of a service runs and with what environment, for a test that runs the
//! same processes on this host (there is no Docker daemon here).

use std::collections::BTreeMap;

use serde_norway::Value;

use super::repo;

pub struct Compose {
    doc: Value,
    /// The image's `ENTRYPOINT`.
    entrypoint: Vec<String>,
    /// The image's `ENV`, in the runtime stage.
    image_env: Vec<(String, String)>,
}

/// What a service's container runs: the arguments after the `trestle` program, and its
/// environment (the image's, then the service's own, later ones winning).
pub struct Process {
    pub args: Vec<String>,
    pub env: Vec<(String, String)>,
}

fn strings(value: &Value, what: &str) -> Vec<String> {
    value
        .as_sequence()
        .unwrap_or_else(|| panic!("{what} is a list"))
        .iter()
        .map(|v| {
            v.as_str()
                .unwrap_or_else(|| panic!("{what} holds strings"))
                .to_string()
        })
        .collect()
}

impl Compose {
    pub fn read() -> Compose {
        let text = std::fs::read_to_string(repo().join("docker/compose.yaml")).unwrap();
        let mut doc: Value = serde_norway::from_str(&text).expect("docker/compose.yaml parses");
        doc.apply_merge().expect("compose.yaml's merges apply");
        let dockerfile = std::fs::read_to_string(repo().join("docker/Dockerfile")).unwrap();
        // The runtime stage: after the last FROM. Continued lines joined.
        let runtime = dockerfile
            .rsplit_once("\nFROM ")
            .expect("a FROM line")
            .1
            .replace("\\\n", " ");
        let mut entrypoint = None;
        let mut image_env = vec![];
        for line in runtime.lines() {
            if let Some(json) = line.strip_prefix("ENTRYPOINT ") {
                entrypoint = Some(serde_json::from_str(json).expect("ENTRYPOINT in exec form"));
            } else if let Some(pairs) = line.strip_prefix("ENV ") {
                for pair in pairs.split_whitespace() {
                    let (k, v) = pair.split_once('=').expect("ENV in KEY=value form");
                    image_env.push((k.to_string(), v.to_string()));
                }
            }
        }
        Compose {
            doc,
            entrypoint: entrypoint.expect("the image has an ENTRYPOINT"),
            image_env,
        }
    }

    fn service(&self, name: &str) -> &Value {
        self.doc["services"]
            .get(name)
            .unwrap_or_else(|| panic!("compose.yaml has no service {name}"))
    }

    /// A service's own `environment` (a mapping).
    pub fn environment(&self, name: &str) -> BTreeMap<String, String> {
        let Some(env) = self.service(name).get("environment") else {
            return BTreeMap::new();
        };
        env.as_mapping()
            .expect("environment as a mapping")
            .iter()
            .map(|(k, v)| {
                let value = match v {
                    Value::String(s) => s.clone(),
                    Value::Number(n) => n.to_string(),
                    other => panic!("environment value {other:?}"),
                };
                (k.as_str().unwrap().to_string(), value)
            })
            .collect()
    }

    /// What a container of the `trestle` image for service `name` runs.
    pub fn process(&self, name: &str) -> Process {
        let service = self.service(name);
        assert_eq!(
            service["image"].as_str(),
            Some("trestle"),
            "{name} runs the trestle image"
        );
        let mut argv = match service.get("entrypoint") {
            Some(e) => strings(e, "entrypoint"),
            None => self.entrypoint.clone(),
        };
        if let Some(command) = service.get("command") {
            argv.extend(strings(command, "command"));
        }
        assert_eq!(
            argv.first().map(String::as_str),
            Some("trestle"),
            "{name} runs the trestle program: {argv:?}"
        );
        argv.remove(0);
        let mut env = self.image_env.clone();
        env.extend(self.environment(name));
        Process { args: argv, env }
    }

    /// A service's health check (`healthcheck.test`, in exec form, without its "CMD").
    pub fn healthcheck(&self, name: &str) -> Vec<String> {
        let mut test = strings(&self.service(name)["healthcheck"]["test"], "healthcheck");
        assert_eq!(test.remove(0), "CMD", "{name}'s health check in exec form");
        test
    }

    /// How many containers of a service `docker compose up` starts.
    pub fn replicas(&self, name: &str) -> u64 {
        self.service(name)
            .get("deploy")
            .and_then(|d| d.get("replicas"))
            .map_or(1, |r| r.as_u64().expect("replicas is a number"))
    }
}
