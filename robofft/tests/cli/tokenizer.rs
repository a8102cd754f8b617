//! The SentencePiece models openpi and RLinf ship (`paligemma_tokenizer.model`), read directly: ids equal the
//! `sentencepiece` package's on a BPE model with byte fallback that the test trains itself, over accents,
//! emoji, digits, repeated spaces, newlines, scripts the model never saw; and `robofft tokenize` prints the
//! prompt π0 sees.

use super::common::*;

const TRAIN_AND_ENCODE: &str = r#"
import json, random, sys
import sentencepiece as spm
out, texts = sys.argv[1], json.loads(sys.argv[2])
random.seed(0)
words = "pick up the black bowl between the plate and the ramekin and place it on the plate open the top drawer of the cabinet put the bowl on the stove turn on the stove reach the red target naïve café über straße 日本語 テスト 🤖 robots 123 4567 89".split()
lines = [" ".join(random.choice(words) for _ in range(random.randint(3, 12))) for _ in range(3000)]
# PaliGemma's settings: BPE, byte fallback, identity normaliser, no dummy prefix, whitespace kept.
spm.SentencePieceTrainer.train(sentence_iterator=iter(lines), model_prefix=out, vocab_size=400, model_type="bpe",
    byte_fallback=True, normalization_rule_name="identity", add_dummy_prefix=False, remove_extra_whitespaces=False,
    split_digits=True, pad_id=0, eos_id=1, bos_id=2, unk_id=3, pad_piece="<pad>", eos_piece="<eos>", bos_piece="<bos>",
    unk_piece="<unk>", allow_whitespace_only_pieces=True,
    split_by_whitespace=False, minloglevel=2)
sp = spm.SentencePieceProcessor(model_file=out + ".model")
clean = lambda t: t.strip().replace("_", " ").replace("\n", " ")
print(json.dumps([{"ids": sp.encode(t), "prompt": [sp.bos_id()] + sp.encode(clean(t)) + sp.encode("\n")} for t in texts]))
"#;

#[test]
fn sentencepiece_ids_equal_the_sentencepiece_package() {
    let dir = tempfile::tempdir().unwrap();
    let texts = [
        "pick up the black bowl between the plate and the ramekin and place it on the plate",
        "  double  spaces  and a trailing one ",
        "naïve café über straße",
        "🤖 robots 🤖🤖 and ⚙ gears",
        "line\nbreak\n\nand\ttab",
        "digits 2026 and 1234567890",
        "日本語 テスト 中文 ñandú",
        "put_the_bowl_on_the_stove",
        "x",
    ];
    let texts_json = serde_json::to_string(&texts).unwrap();
    let model = dir.path().join("bpe");
    let out = Command::new(reference_python()).args(["-c", TRAIN_AND_ENCODE, model.to_str().unwrap(), &texts_json]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let want: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();

    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
    std::fs::remove_file(ck.join("tokenizer.json")).unwrap();
    std::fs::copy(dir.path().join("bpe.model"), ck.join("paligemma_tokenizer.model")).unwrap();
    assert!(ok(&robofft(&["info", ck.to_str().unwrap()])).contains("paligemma_tokenizer.model"));
    for (text, want) in texts.iter().zip(&want) {
        let got: serde_json::Value = serde_json::from_str(&ok(&robofft(&["tokenize", "--checkpoint", ck.to_str().unwrap(), "--json", text]))).unwrap();
        assert_eq!(got["ids"], want["ids"], "ids of {text:?}: {}", got["pieces"]);
        // The prompt: [BOS] + cleaned text + "\n", right-padded with 0 to the prompt length (tiny: 16).
        let prompt: Vec<u64> = want["prompt"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let got_prompt: Vec<u64> = got["prompt_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let n = prompt.len().min(16);
        assert_eq!(got_prompt[..n], prompt[..n], "prompt of {text:?}");
        assert!(got_prompt[n..].iter().all(|&i| i == 0));
        assert_eq!(got["truncated"], serde_json::json!(prompt.len() > 16));
    }
    // The table form names the tokenizer and shows the prompt.
    let table = ok(&robofft(&["tokenize", "--checkpoint", ck.to_str().unwrap(), "pick up the bowl"]));
    assert!(table.contains("paligemma_tokenizer.model") && table.contains("π0 prompt") && table.contains("pieces"), "{table}");
    // A checkpoint without a tokenizer says where it looked.
    std::fs::remove_file(ck.join("paligemma_tokenizer.model")).unwrap();
    let e = err_of(
        &Command::new(env!("CARGO_BIN_EXE_robofft"))
            .args(["tokenize", "--checkpoint", ck.to_str().unwrap(), "x"])
            .env("HOME", dir.path())
            .env_remove("OPENPI_DATA_HOME")
            .output()
            .unwrap(),
    );
    assert!(e.contains("no prompt tokenizer found") && e.contains("tokenizer.json") && e.contains(".cache/openpi/paligemma_tokenizer.model"), "{e}");
    // An explicit `policy.tokenizer` is what a run uses.
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("run");
    let tok = dir.path().join("bpe.model");
    let (ck_set, tok_set) = (format!("policy.checkpoint={}", ck.display()), format!("policy.tokenizer={}", tok.display()));
    let mut args = vec!["finetune", "--config", quick.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--set", &ck_set, "--set", &tok_set];
    for s in [
        "rl.iterations=1",
        "rl.rollout.num_envs=2",
        "rl.rollout.episodes_per_env=1",
        "rl.ppo.minibatch_size=4",
        "rl.ppo.micro_batch_size=4",
        "eval.every=0",
        "eval.episodes=2",
    ] {
        args.extend(["--set", s]);
    }
    let out = ok(&robofft(&args));
    assert!(out.contains(&format!("tokenizer {}", tok.display())), "{out}");
    // …and finds openpi's cache, as RLinf users have it.
    std::fs::create_dir_all(dir.path().join(".cache/openpi")).unwrap();
    std::fs::copy(dir.path().join("bpe.model"), dir.path().join(".cache/openpi/paligemma_tokenizer.model")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_robofft"))
        .args(["tokenize", "--checkpoint", ck.to_str().unwrap(), "--json", texts[0]])
        .env("HOME", dir.path())
        .env_remove("OPENPI_DATA_HOME")
        .output()
        .unwrap();
    let got: serde_json::Value = serde_json::from_str(&ok(&out)).unwrap();
    assert_eq!(got["ids"], want[0]["ids"]);
}
