# Every page kind and every item kind of a study flow, in one short study: a tour for
# experimenters (and the protocol the browser test walks). Docs: docs/protocols.md.
# Validate with: ida-study protocol check study_protocols/showcase.yaml
name: showcase
version: "1.0"
title: IDA Study showcase
description: One page of every kind; two conditions, one block each of two episodes.
steps_per_second: 50
step_limit: 500           # 10 s per episode
countdown_s: 1.0
show_interventions: true

conditions:
  - id: pilot_only
    label: A
    mode: pilot
  - id: ida
    label: B
    mode: ida
    gamma: 0.2

episodes_per_block: 2
counterbalancing: williams

flow:
  - kind: consent
    text: |
      ## Consent

      This is a **showcase** of the pages a study can have. Press **I agree** to continue.

  - kind: questionnaire
    id: about_you
    title: About you
    intro: A few questions first. Questions marked * must be answered.
    items:
      - id: age_band
        kind: choice
        text: How old are you?
        options: ["18-24", "25-34", "35-44", "45 or older"]
      - id: devices
        kind: choice
        multiple: true
        required: false
        text: Which of these do you play games on? (choose any)
        options: [Computer, Console, Phone, None of these]
      - id: years_gaming
        kind: number
        text: For how many years have you played video games?
        min: 0
        max: 80
        unit: years
      - id: years_gaming_again
        kind: number
        text: Please type the same number of years again.
        min: 0
        max: 80
        unit: years
      - id: confidence
        kind: likert
        text: I am good at video games.
        scale_min: 1
        scale_max: 5
        anchors: {1: Not at all, 5: Very much}
      - id: attention_likert
        kind: likert
        text: This is an attention check. Please choose 4.
        scale_min: 1
        scale_max: 5
        expect: 4
    checks:
      - rule: equal
        items: [years_gaming, years_gaming_again]
        message: The two numbers of years do not match. Please check them.

  - kind: text
    id: instructions
    title: How to fly
    min_seconds: 3
    text: |
      Land on the pad between the flags. **Up arrow / W**: main engine; **left / right / A / D**:
      side engines. Continue becomes available after a few seconds.

  - kind: input_check
    text: Try each control once.

  - kind: practice
    until: {landed: 1, max_episodes: 2}
    text: Fly until you land once (at most two episodes).

  - kind: blocks
    instructions:
      pilot_only: "You now fly with **assistant {label}**."
      ida: "You now fly with **assistant {label}**."
    after_each_block:
      id: round
      title: About this round
      items:
        - id: ease
          text: Landing the spacecraft was easy.
        - id: tlx_mental
          kind: slider
          step: 5
          left_label: Very low
          right_label: Very high
          text: "Mental demand: how mentally demanding was the task?"

  - kind: questionnaire
    id: final
    title: At the end
    timeout_seconds: 600
    items:
      - id: ranking
        kind: ranking
        text: Rank the assistants from best (top) to worst (bottom).
      - id: word
        kind: text
        multiline: false
        max_length: 40
        text: Type the word "lander" (an attention check).
        expect: lander
      - id: comments
        kind: text
        text: Any comments? (optional)

  - kind: text
    id: break
    title: A short break
    timeout_seconds: 5
    text: This page moves on by itself when its countdown ends.

  - kind: text
    id: debrief
    title: Debrief
    text: Assistant B was **IDA**, which takes over only when its action is clearly better.

  - kind: completion
    code: SHOWCASE-DONE
    message: That was every kind of page. Thank you!
